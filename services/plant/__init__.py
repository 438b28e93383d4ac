"""The plant service (`python -m services.plant --help`)."""
