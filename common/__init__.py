"""Shared pieces of telerehab: plant, config, wire protocol, engine and the command line."""
