"""The daemon's runtime: frame queue, worker pool, ordered stage, publishers, health.

`daemon.Daemon` builds everything from a `rigd.config.Config`; `replay` feeds a recording
through the same pipeline.
"""
