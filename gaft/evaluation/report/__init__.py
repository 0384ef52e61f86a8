"""``gaft report``'s library: Tables 1-3, paired ΔF2 and Figure 2 from run directories (docs/method.md §11).

``cells`` writes numbers, ``tables`` makes the rows of every table, ``figure`` draws Figure 2, ``text``
writes report.md, and ``build`` runs them in order over the run directories.
"""

from gaft.evaluation.report.build import build_report

__all__ = ["build_report"]
