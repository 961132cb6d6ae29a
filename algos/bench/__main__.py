"""``python -m algos.bench``: :func:`algos.bench.cli.main`."""

from algos.bench.cli import main

main()
