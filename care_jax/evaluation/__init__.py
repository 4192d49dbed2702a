"""The library behind eval.py: splits (which scenarios), runner (simulate + score), report
(metrics.json, report.md tables) and plots (tail-risk curves, ECDF, per-type scores, GIFs)."""
