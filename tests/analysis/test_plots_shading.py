"""The network events' spans on the time-axis figures."""

from __future__ import annotations

import io
from typing import Any

from matplotlib.figure import Figure

from delayfleet.analysis.plots import _shade


def test_the_top_axes_names_each_event_and_every_axes_shades_it() -> None:
    fig = Figure()
    top, bottom = fig.subplots(2, 1, sharex=True)
    spans = [(1.0, 2.5, "partition of robot 2"), (3.0, 4.0, "+300 ms delay")]
    _shade(top, spans, name=True)
    _shade(bottom, spans)
    assert [t.get_text() for t in top.texts] == [" partition of robot 2", " +300 ms delay"]
    assert len(bottom.texts) == 0
    for ax in (top, bottom):
        shaded = [p for p in ax.patches if p.get_label().startswith("network: ")]
        assert [p.get_label() for p in shaded] == [f"network: {w}" for _, _, w in spans]


def test_the_names_of_overlapping_events_are_not_written_over_each_other() -> None:
    """An event that starts while an earlier one is on has its name one line lower (a
    trial's two overlapping events printed over each other in edges.png)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from delayfleet.analysis.plots import _shade

    fig, ax = plt.subplots()
    _shade(ax, [(1.0, 3.0, "a"), (2.0, 4.0, "b"), (5.0, 6.0, "c")], name=True)
    assert [round(t.get_position()[1], 2) for t in ax.texts] == [0.98, 0.92, 0.98]
    plt.close(fig)


def test_only_events_that_happened_are_shaded_and_cut_at_the_logs_end(tmp_path: Any) -> None:
    """An event after a 2 s run's end, or shorter than 1 ns, never happened: not shaded
    (a trial's 20 s plots were stretched to an event at 25 s); one still on at the end is
    shaded to the end."""
    from delayfleet.analysis.plots import _event_spans
    from delayfleet.analysis.reader import read_stream
    from tests.conftest import hexagon, run_recorded

    events = (
        "netem.event=[{ at_s = 0.5, duration_s = 0.5, partition = true }, "
        "{ at_s = 1.5, duration_s = 3.0, delay_ms = 50.0 }, "
        "{ at_s = 1.2, duration_s = 1e-10, loss = 0.5 }, "
        "{ at_s = 25.0, duration_s = 1.0, partition = true }]"
    )
    sc = hexagon("run.duration_s=2", "control.solver=closed_form", events)
    log = read_stream(io.BytesIO(run_recorded(sc)[1]))
    assert _event_spans(log) == [
        (0.5, 1.0, "partition on every link"),
        (1.5, 2.0, "+50 ms delay on every link"),
    ]
