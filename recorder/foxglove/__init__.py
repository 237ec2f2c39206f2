"""Foxglove live view of a run: derived channels (:mod:`.views`), the SDK server (:mod:`.live`), the layout (:mod:`.layout`).

Only :mod:`.live` and the waterfall encoder need the Foxglove SDK (``pip install 'pide[foxglove]'``).
"""
