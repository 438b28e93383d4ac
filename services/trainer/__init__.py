"""The trainer service (`python -m services.trainer --help`)."""
