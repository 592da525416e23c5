"""Pure algorithms on arrays and typed records; no file I/O here."""
