"""The Foxglove layout hicdev ships (hicdev/data/foxglove-layout.json), built with foxglove.layouts.

    .venv/bin/python -m hicdev.live.layout > hicdev/data/foxglove-layout.json

Panels: force (/force fx, fy, fz), cart positions with their set-points (/axes),
the admittance's input and perturbation forces (/admittance), the events and, for
protocols, trial number and phase over time (/events kind and trial), and the
last event in full. tests/test_live.py checks the shipped file is this output.
"""

from __future__ import annotations


def build_layout() -> str:
    import foxglove.layouts as fl

    def plot(title: str, series: list[tuple[str, str]]):
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=label, timestamp_method="receiveTime") for v, label in series]))

    force = plot("force [N]", [("/force.fx", "fx [N]"), ("/force.fy", "fy [N]"), ("/force.fz", "fz [N]")])
    positions = plot("cart positions and set-points [m]", [
        ("/axes.x1", "x1 [m]"), ("/axes.target1", "set-point x1 [m]"),
        ("/axes.x2", "x2 [m]"), ("/axes.target2", "set-point x2 [m]")])
    admittance = plot("admittance input and perturbation [N]", [
        ("/admittance.u1", "u1 [N]"), ("/admittance.u2", "u2 [N]"),
        ("/admittance.upert1", "perturbation 1 [N]"), ("/admittance.upert2", "perturbation 2 [N]")])
    states = fl.StateTransitionsPanel(title="events, trial and phase", config=fl.StateTransitionsConfig(paths=[
        fl.StateTransitionsSeries(value="/events.kind", label="event / phase"),
        fl.StateTransitionsSeries(value="/events.trial", label="trial")]))
    last_event = fl.RawMessagesPanel(title="last event", config=fl.RawMessagesConfig(topic_path="/events"))

    def row(*panels, proportions=None):
        props = proportions or [1] * len(panels)
        return fl.SplitContainer(direction="row",
                                 items=[fl.SplitItem(proportion=p, content=c) for p, c in zip(props, panels)])

    layout = fl.Layout(content=fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=row(force, positions)),
        fl.SplitItem(proportion=1, content=row(admittance, states, last_event, proportions=[2, 2, 1])),
    ]))
    return layout.to_json()


if __name__ == "__main__":
    print(build_layout())
