"""Analysis of finished runs and sweeps: from run folders to figures, tables and a report.

Read top to bottom:

    runs.py       find run folders, read them into one tidy table
    scores.py     final returns per run, normalised per task
    curves.py     learning curves, mean +- std over seeds
    usage.py      selector usage over training per component
    episode.py    one deterministic episode: selector probabilities and actions (paper Figure 2)
    embedding.py  t-SNE of the visited states, coloured by the component that acted
    aggregate.py  IQM / median / mean across tasks with stratified-bootstrap CIs (arch, seeded)
    report.py     everything above into SWEEP/report/ (``hmp report``)
    study.py      several sweeps as the paper's figures, from a study file (``hmp report STUDY.toml``)
    plotting.py   matplotlib on the Agg backend, one colour per component

Nothing is imported here: the command line builds its parser from ``report.add_arguments``
without loading JAX, pandas or matplotlib.
"""
