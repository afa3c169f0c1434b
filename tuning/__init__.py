"""Gain optimisation for fatjax controllers (see tuning/README section in the top README)."""
