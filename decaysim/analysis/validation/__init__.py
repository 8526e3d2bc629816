"""Validation suite: one metric per claim of the thesis' result sections, and forensic timings.

Modules: :mod:`~decaysim.analysis.validation.livor` (F17 Figs. 29-35),
:mod:`~decaysim.analysis.validation.forensic` (timing table and Lab trajectory of livor),
:mod:`~decaysim.analysis.validation.mummification` (Figs. 46-52 and 58-60),
:mod:`~decaysim.analysis.validation.weathering` (Figs. 15-19),
:mod:`~decaysim.analysis.validation.report` (:func:`run_all`, behind
``decaysim validate all --out DIR``). The scenarios are the TOML files of the repository's
``validation/`` folder; see its README.
"""

from decaysim.analysis.validation.report import run_all

__all__ = ["run_all"]
