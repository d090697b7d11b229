"""Experiments: the end-to-end stages behind the CLI (evaluate, sweep, quickstart, reproduce).

This layer sits between ``crowdlens.cli`` and the library layers: it loads checkpoints,
runs evaluations, writes tables and recordings (through ``crowdlens.viz``) and reports.
"""
