"""Training the cascade with torch, in parts (see :mod:`models.train`)."""
