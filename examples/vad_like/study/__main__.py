"""``python -m examples.vad_like.study``: see :mod:`examples.vad_like.study`."""

from . import main

main()
