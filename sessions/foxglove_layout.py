"""The Foxglove layout of a benchctl session, live (``close-loop --live``) or from a file.

WFS and science images side by side on top; below, the Strehl ratio and the residual
(full pupil) against time and the current modal command as a bar chart (the array against
its index, drawn as steps). Built with the layout classes of the ``foxglove-sdk`` package; the
JSON ships as ``sessions/foxglove_layout.json`` (``python -m sessions.foxglove_layout``
rewrites it; a test checks that it is current). In the Foxglove app: Layouts → Import.
"""

from __future__ import annotations

import sys
from pathlib import Path

from sessions import schemas

LAYOUT_FILE = Path(__file__).with_name("foxglove_layout.json")


def build_layout():
    """The layout as a ``foxglove.layouts.Layout``."""
    import foxglove.layouts as fl

    def image(topic: str, title: str):
        return fl.ImagePanel(title=title, config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=topic)))

    def over_time(field: str, title: str, label: str, colour: str):
        series = fl.PlotSeries(
            value=f"{schemas.LOOP_TELEMETRY}.{field}", label=label, color=colour, timestamp_method="receiveTime"
        )
        return fl.PlotPanel(
            title=title,
            config=fl.PlotConfig(paths=[series], x_axis_val="timestamp", y_axis_label=label, show_legend=True),
        )

    command = fl.PlotPanel(
        title="modal command (rad rms, Noll j = 2 + index)",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(
                    value=f"{schemas.LOOP_COMMAND}.modes_rad[:]",
                    label="command, rad",
                    color="#4e98e2",
                    line_interpolation="step",
                )
            ],
            x_axis_val="index",
            x_axis_label="mode index (Noll j - 2)",
            y_axis_label="command (rad rms)",
        ),
    )
    images = fl.SplitContainer(
        direction="row",
        items=[
            fl.SplitItem(content=image(schemas.WFS_IMAGE, "WFS camera")),
            fl.SplitItem(content=image(schemas.SCIENCE_IMAGE, "science camera")),
        ],
    )
    plots = fl.SplitContainer(
        direction="row",
        items=[
            fl.SplitItem(content=over_time("strehl", "Strehl ratio", "Strehl ratio", "#f5774d")),
            fl.SplitItem(
                content=over_time(
                    "residual_rms_nm", "residual (full pupil, simulation)", "residual rms (nm)", "#4ee2a0"
                )
            ),
            fl.SplitItem(content=command),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="column",
            items=[fl.SplitItem(proportion=3, content=images), fl.SplitItem(proportion=2, content=plots)],
        )
    )


def layout_json() -> str:
    import json

    return json.dumps(json.loads(build_layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    LAYOUT_FILE.write_text(layout_json())
    print(f"wrote {LAYOUT_FILE}", file=sys.stderr)
