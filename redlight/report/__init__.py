"""Reports from ``runs/``: tables, figures, the HTML page, and readers for offline W&B run files."""
