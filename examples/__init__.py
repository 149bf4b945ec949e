"""Examples built on pgs-supervision (run as ``python -m examples.vad_like.<module>``)."""
