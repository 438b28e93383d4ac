"""The recorder service (`python -m services.recorder --help`)."""
