"""The fuzzyforce application: command line, control loop host, web console."""
