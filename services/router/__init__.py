"""The router service (`python -m services.router --help`)."""
