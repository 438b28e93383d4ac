"""The mocap service (`python -m services.mocap --help`)."""
