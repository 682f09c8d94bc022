"""The laws of paper section 5 that turn flow and chemistry into surface speeds of the bodies."""
