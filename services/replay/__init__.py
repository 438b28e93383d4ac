"""The replay service (`python -m services.replay --help`)."""
