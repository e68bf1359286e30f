"""Bring-up of the piezo stage graph: in-process runner, experiments, bag recorder."""
