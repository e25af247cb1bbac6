"""Experiments on the cores, in process: studies, the in-process lockstep runner, baselines."""
