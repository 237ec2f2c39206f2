"""Foxglove live view of a run.

Derived channels (:mod:`.views`), the SDK server fed from the recorder (:mod:`.live`) and the
shipped layout (:mod:`.layout`). Only :mod:`.live` and the waterfall encoder need the Foxglove SDK
(``pip install 'pide[foxglove]'``).
"""
