"""Recording to MCAP and reading recordings back.

- `schemas`: topic names, JSON Schemas, encode/decode (RawImage for images, JSON else).
- `writer`: `Recorder`, one writer thread behind a bounded queue, rotation, fsync.
- `reader`: `open_recording` for finished and crashed (unfinished) files.
- `recover`: rewrite a crashed recording into a finished, indexed file.
"""
