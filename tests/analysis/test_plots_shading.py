"""The network events' spans on the time-axis figures."""

from __future__ import annotations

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
