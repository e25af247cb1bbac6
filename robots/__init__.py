"""A robot process: it knows only its own observation and what its IR links hear."""
