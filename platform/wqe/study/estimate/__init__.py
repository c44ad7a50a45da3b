"""What a study will cost on this machine, before it runs: ``platform study estimate`` and ``study create``.

- :mod:`.model`: the arithmetic (pure: extrapolating a pilot's measures, the queue on N workers, the peaks);
- :mod:`.load`: reading a study's work left from the store (read only);
- :mod:`.pilot`: timing one short pack of a study's own runs (the trainer, storing nothing);
- :mod:`.estimator`: the three together (:func:`~wqe.study.estimate.estimator.estimate_study`);
- :mod:`.record`: a study's recorded estimate (``study create`` writes it, the dashboard reads it; torch-free).

Nothing is imported here: the dashboard imports :mod:`.record` without torch.
"""
