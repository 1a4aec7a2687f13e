"""Device I/O behind small interfaces, each with a real driver and a simulated twin."""
