"""Call the controller the way another stack would: one state in, one action out.

Run: ``python examples/controller_basic.py``
"""

from cdqp import Controller, Params, VehicleState

ctl = Controller(Params())  # defaults of docs/design.md §2, Zabat drag, sampled-time form

states = {
    "free road": VehicleState(v=30.0),
    "closing in": VehicleState(v=28.0, gap=35.0, v_ahead=24.0, a_ahead=-1.0),
    "falling behind at v_min": VehicleState(v=20.0, gap=50.0, v_ahead=26.0, a_ahead=0.0),
    "too close (emergency)": {"v": 30.0, "gap": 3.0, "v_ahead": 22.0},
}
for label, state in states.items():
    r = ctl.solve(state)
    print(f"{label:26s} a={r.accel:+.3f} m/s^2  status={r.status:9s} role={r.role:8s} "
          f"active={list(r.active)} dropped={list(r.dropped)} conditions={list(r.conditions)}")
