"""Query generation and selection: candidates (which segments), uncertainty (which pairs), schemes."""
