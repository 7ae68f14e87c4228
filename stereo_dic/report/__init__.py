"""Overlays, figures, HTML reports and exports."""
