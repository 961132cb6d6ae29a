"""Our agents against their peers, timed in one interleaved run: ``python -m algos.bench``
(:mod:`algos.bench.cli`); SAC's tables in :mod:`algos.bench.sac`, its gradient step by batch in
:mod:`algos.bench.step`, time to threshold in :mod:`algos.bench.threshold` over the race of
:mod:`algos.bench.race`."""
