"""The trainer: PEBBLE (SAC, unsupervised pre-training, a reward ensemble trained on pairwise
preferences) with the query schemes of `trainer/queries/` (BPref's, DUO's and QPA's), the
paper's other baselines SURF, RUNE and MRN, the B-Pref scripted teachers, off-screen rendering
of the chosen pairs and the link to the labeling service. `rlhf train` runs it (`cli.py`,
`loop.py`); `result.load_run` loads what a run learnt. docs/training.md describes it."""
