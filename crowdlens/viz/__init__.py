"""Visualization: reads results (episode records, tables) and writes Rerun recordings and plots."""
