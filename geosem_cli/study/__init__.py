"""`geosem study`: the paper's ablation and analysis at small scale, end to end and resumable.

options (the knobs), runner (the stages, run as `geosem` subprocesses), outputs (what they wrote,
read back), stats, tables and report (the generated markdown), command (the subcommand).
"""
