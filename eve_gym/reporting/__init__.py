"""eve_gym.reporting: what is published from eve-eval run folders (``eve-report``, :mod:`eve_gym.cli.report`).

Reads the run folders that evaluation writes (:mod:`eve_gym.runs`, with the statistics of
:mod:`eve_gym.metrics`: base modules) and imports nothing of :mod:`eve_gym.eval`; evaluation calls
:func:`eve_gym.reporting.report.write_report` at the end of a run, eve-calibrate
:func:`eve_gym.reporting.calibration.format_report`.

* :mod:`~eve_gym.reporting.report`: ``summary.json`` / ``summary.txt`` of a run (k/n, Wilson, McNemar, failure modes)
* :mod:`~eve_gym.reporting.calibration`: the text of an eve-calibrate result
* :mod:`~eve_gym.reporting.outcomes`: an episode's outcome label, shared by the tables, the Sankey and the page
* :mod:`~eve_gym.reporting.sankey`, :mod:`~eve_gym.reporting.html_report`: the diagrams and ``report.html``
* :mod:`~eve_gym.reporting.tables`: Markdown tables across run folders (``eve-report tables``)
* :mod:`~eve_gym.reporting.frontier`: success against verifier calls (``eve-report frontier``)
* :mod:`~eve_gym.reporting.headline`: the published tables from ``docs/results/tables.json`` and their
  ``{{ ... }}`` templates (``eve-report headline --check / --write``)
* :mod:`~eve_gym.reporting.results_doc`: docs/results.md (``eve-report results-doc``)
* :mod:`~eve_gym.reporting.diagnose_phases`, :mod:`~eve_gym.reporting.pixel_compare`,
  :mod:`~eve_gym.reporting.legibility_agreement`: the diagnoses docs/results cites
"""
