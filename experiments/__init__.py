"""Configs, the zenform CLI, sweeps and run-directory tools."""
