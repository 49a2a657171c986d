"""Training and evaluating the networks (chapter 05).

- :mod:`.trainer` — the generator/discriminator alternation, schedule, logs.
- :mod:`.checkpoint` — the file format of a run; resume after an interruption.
- :mod:`.distributed` — data-parallel runs under ``torchrun``.
- :mod:`.evaluate` — per-vertex error, detail measures, the clothing-type judge.
- :mod:`.table2` — the paper's Table 2 with seeds and confidence intervals.
"""
