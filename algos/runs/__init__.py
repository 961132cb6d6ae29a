"""Runs and experiments: the layer between the agents (``algos``) and the studies (``hpo``).

A run (:mod:`algos.runs.trainer`) is the one thing that trains, checkpoints, pauses and resumes an
agent; its folder (:mod:`algos.runs.folder`) is what it leaves. An experiment
(:mod:`algos.runs.spec`, :mod:`algos.runs.experiment`) is a set of runs, configs x seeds, that
``python -m algos.train`` starts and :mod:`algos.runs.summary` tabulates. This layer imports the
agents and never :mod:`hpo`, which builds its trials and validations out of runs.
"""
