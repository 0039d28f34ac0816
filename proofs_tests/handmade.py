"""Hand-made scenes for the tests: the example scene file's road and timing with the vehicles a test needs."""

import copy

from shieldpis import Scene

from .test_scene import EXAMPLE


def _scene(vehicles, actions):
    """The example scene with these vehicles and proposed actions."""
    d = copy.deepcopy(EXAMPLE)
    d["vehicles"], d["actions"] = vehicles, actions
    return Scene.from_dict(d)


def _cav(x, y, speed, lane, **kw):
    """A CAV (id ``cav0`` unless ``id=`` says otherwise) heading along the road."""
    return {"id": "cav0", "kind": "cav", "x": x, "y": y, "heading": 0.0, "speed": speed, "lane": lane, **kw}


def _hv(vid, x, y, speed, lane, **kw):
    """An HV heading along the road at its target speed."""
    return {"id": vid, "kind": "hv", "x": x, "y": y, "heading": 0.0, "speed": speed, "lane": lane,
            "target_speed": speed, **kw}
