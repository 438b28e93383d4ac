"""The agent service (`python -m services.agent --help`)."""
