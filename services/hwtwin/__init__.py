"""The real arm's stand-in (`python -m services.hwtwin --help`)."""
