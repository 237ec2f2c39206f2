"""The Foxglove layout shipped as ``docs/foxglove/pide-layout.json`` (built here, so its topics are the views').

The file is a layout as the Foxglove app exports and imports it (Layouts, Import from file):
``configById`` maps panel ids ``"<PanelType>!<id>"`` to their configs, ``layout`` is the
mosaic tree of splits (``first``, ``second``, ``direction``, ``splitPercentage``). Every panel
reads a derived channel (``/pide/view/*``), whose topics carry no run id, so the one file
fits every run, live or recorded with ``--foxglove``. docs/FOXGLOVE.md describes the panels.

``python -m recorder.foxglove.layout [PATH]`` writes it (default: print).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from recorder.foxglove.views import CONTROL, NORM, PROFILE, TIMING, WATERFALL

#: panel id -> the derived topic it reads
PANEL_TOPICS = {
    "Plot!profile": PROFILE, "Image!waterfall": WATERFALL, "Plot!control": CONTROL,
    "Plot!norm": NORM, "Plot!timing": TIMING, "Indicator!misses": TIMING, "RawMessages!timing": TIMING,
}


def _series(path: str, label: str, color: str) -> dict:
    return {"value": path, "enabled": True, "timestampMethod": "receiveTime", "label": label, "color": color}


def _plot(title: str, paths: list[dict], *, x: str | None, x_label: str, y_label: str, latest: bool = False) -> dict:
    """A Plot config: against the message path ``x`` (all messages, or the newest one), or against time if None."""
    cfg = {"foxglovePanelTitle": title, "paths": paths, "showXAxisLabels": True, "showYAxisLabels": True,
           "showLegend": True, "legendDisplay": "floating", "showPlotValuesInLegend": True, "isSynced": False,
           "xAxisLabel": x_label, "yAxisLabel": y_label}
    if x is None:
        cfg.update({"xAxisVal": "timestamp", "timeWindowMode": "automatic"})
    else:
        cfg.update({"xAxisVal": "currentCustom" if latest else "custom", "timeRange": "latest" if latest else "all",
                    "xAxisPath": {"value": x, "enabled": True}})
    return cfg


def layout() -> dict:
    """The layout as a JSON-able dict."""
    config = {
        "Plot!profile": _plot("x(s) at the newest state", [_series(f"{PROFILE}.x[:]", "x(s)", "#1f77b4")],
                              x=f"{PROFILE}.s[:]", x_label="s", y_label="x", latest=True),
        "Image!waterfall": {"foxglovePanelTitle": "x(s, t) waterfall (t to the right, s = 1 at the top)",
                            "imageMode": {"imageTopic": WATERFALL}},
        "Plot!control": _plot("U(t): applied and shadow",
                              [_series(f"{CONTROL}.U", "U applied", "#d62728"),
                               _series(f"{CONTROL}.U_shadow", "U shadow", "#2ca02c")],
                              x=f"{CONTROL}.t", x_label="t (plant time)", y_label="U"),
        "Plot!norm": _plot("log10 ||x(t)|| (L2 on [0, 1])", [_series(f"{NORM}.log10_x_norm", "log10 ||x||", "#9467bd")],
                           x=f"{NORM}.t", x_label="t (plant time)", y_label="log10 ||x||"),
        "Plot!timing": _plot("round trip and controller compute [us]",
                             [_series(f"{TIMING}.rtt_us", "round trip", "#ff7f0e"),
                              _series(f"{TIMING}.compute_us", "controller compute", "#8c564b")],
                             x=None, x_label="receive time", y_label="us"),
        "Indicator!misses": {"foxglovePanelTitle": "deadline misses", "path": f"{TIMING}.deadline_misses",
                             "style": "background", "fallbackColor": "#2ca02c", "fallbackLabel": "no deadline missed",
                             "rules": [{"operator": ">", "rawValue": "0", "color": "#d62728",
                                        "label": "deadline(s) missed"}]},
        "RawMessages!timing": {"foxglovePanelTitle": "loop timing", "topicPath": TIMING, "diffEnabled": False,
                               "diffMethod": "custom", "diffTopicPath": "", "showFullMessageForDiff": False,
                               "expansion": "all"},
    }
    tree = {
        "direction": "row", "splitPercentage": 50,
        "first": {"direction": "column", "splitPercentage": 45, "first": "Plot!profile", "second": "Image!waterfall"},
        "second": {
            "direction": "column", "splitPercentage": 33,
            "first": "Plot!control",
            "second": {
                "direction": "column", "splitPercentage": 50, "first": "Plot!norm",
                "second": {"direction": "row", "splitPercentage": 60, "first": "Plot!timing",
                           "second": {"direction": "column", "splitPercentage": 30, "first": "Indicator!misses",
                                      "second": "RawMessages!timing"}},
            },
        },
    }
    return {"configById": config, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1},
            "layout": tree}


def main(argv: list[str] | None = None) -> int:
    """``python -m recorder.foxglove.layout [PATH [--overwrite]]``: the layout to PATH (created; an existing
    file is replaced only with ``--overwrite``) or to stdout."""
    from pide.errors import InputError
    from pide.paths import create_exclusive

    argv = sys.argv[1:] if argv is None else list(argv)
    overwrite = "--overwrite" in argv
    paths = [a for a in argv if a != "--overwrite"]
    text = json.dumps(layout(), indent=2) + "\n"
    if paths:
        try:
            with create_exclusive(Path(paths[0]), overwrite=overwrite, what="layout") as f:
                f.write(text.encode())
        except InputError as exc:
            print(f"layout: {exc}", file=sys.stderr)
            return 2
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
