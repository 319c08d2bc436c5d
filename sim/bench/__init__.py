"""The intervention-rate benchmark (``safety-bench``, ``make bench``), one concept per module:

- :mod:`~sim.bench.matrix`: what a run covers (:class:`~sim.bench.matrix.RunConfig`, the perturbation
  panel, episodes, the configuration hash, the seeded initial states);
- :mod:`~sim.bench.episode`: one episode in a worker (plant, policy, filter or sidecar, the trace);
- :mod:`~sim.bench.record`: the run folder on disk (``episodes.jsonl``, parquet traces, atomic writes,
  resume, where run folders go);
- :mod:`~sim.bench.runner`: the process pool, training, the extras and the progress bar;
  :mod:`~sim.bench.worker`: worker set-up, and workers exit when the parent dies;
- :mod:`~sim.bench.metrics` (per episode) and :mod:`~sim.bench.stats` (aggregates, intervals, paired
  off/on comparison);
- :mod:`~sim.bench.report`: rebuilds the record from :mod:`~sim.bench.summary` (``summary.json``),
  :mod:`~sim.bench.plots` (PNGs) and :mod:`~sim.bench.text` (``report.md`` from ``templates/*.j2``);
- :mod:`~sim.bench.pid` (the PID baseline) and :mod:`~sim.bench.sweep` (the Q/R lab);
- :mod:`~sim.bench.cli`: ``safety-bench run | pid | sweep | report``.

This package imports nothing on its own: import the module you need.
"""
