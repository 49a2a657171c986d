"""Training and evaluating the networks (chapter 05).

- :mod:`.trainer` — the loop: batches, the schedule, logs, checkpoints when due, the divergence guard.
- :mod:`.state` — the run's state, what a checkpoint saves (networks, optimisers, step, ε generator).
- :mod:`.steps` — one step: the discriminator's and the generator's updates, as functions of the state.
- :mod:`.checkpoint` — the file format of a run; resume after an interruption.
- :mod:`.distributed` — data-parallel runs under ``torchrun``.
- :mod:`.evaluate` — per-vertex error, detail measures, the clothing-type judge.
- :mod:`.table2` — the paper's Table 2 with seeds and confidence intervals.
"""
