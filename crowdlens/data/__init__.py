"""Datasets: MCAP demonstration files and the transition arrays models train on."""
