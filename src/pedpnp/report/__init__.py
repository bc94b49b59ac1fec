"""The ``tables`` and ``figures`` stages of the DVC pipeline: paper tables and comparison figures
from an ``eval/<variant>/seed<k>/`` tree written by :mod:`pedpnp.evaluate`.

* :mod:`pedpnp.report.spec`: the paper's four tables as data (rows, columns, reference rows);
* :mod:`pedpnp.report.evaldir`: finding and reading the evaluation tree, atomic writes;
* :mod:`pedpnp.report.stats`: mean ± std over seeds and the seed-level significance test;
* :mod:`pedpnp.report.tables`: ``python -m pedpnp.cli.tables --eval eval --out tables``;
* :mod:`pedpnp.report.figures`: ``python -m pedpnp.cli.figures --eval eval --out figures``.
"""
