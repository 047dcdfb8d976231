"""Reports: one finished run as a self-contained HTML page (``svflash report``) and the jobs of a
sweep as a table and a plot (``svflash sweep-report``). See ``run_report.py`` and ``sweep.py``."""
