"""Event triggering: the plan buffer, the supervisory override of eq. (8) and the trigger policies."""
