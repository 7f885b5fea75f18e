"""End-to-End as the paper ran it: End-to-End's model, its decoded grasp executed as it is (no
grasp candidate). It has no fit of its own: it loads End-to-End's (``uses_fit_of``)."""

from __future__ import annotations

from keto.methods.end_to_end import EndToEnd


class EndToEndRaw(EndToEnd):
    name = "end-to-end-raw"
    label = "End-to-End (raw grasp)"
    colour = "tab:red"
    uses_fit_of = "end-to-end"
    snap_grasp = False
