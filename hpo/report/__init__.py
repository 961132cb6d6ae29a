"""The paper's reproduction: ``python -m hpo.report`` (:mod:`hpo.report.cli`, what to run and
running it); :mod:`hpo.report.rows` reads the rows back and decides what each cell shows against
the paper, :mod:`hpo.report.render` writes the Markdown, :mod:`hpo.report.provenance` the
machines and commands, :mod:`hpo.report.tuned` the tuned rows."""
