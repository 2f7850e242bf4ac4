"""Metrics, the paper's figures, the report pages (HTML/markdown) and tables, the class palette."""
