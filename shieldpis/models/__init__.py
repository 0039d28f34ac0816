"""One vectorised truth for vehicle behaviour: highway-env 1.12.1's models, as numpy over batches.

Every function works on arrays with a leading batch of scenes ``E`` and a vehicle axis ``V`` (shapes in the
docstrings); the shield predicts with these, the fast simulator runs them, and both are tested against
highway-env's own vehicle classes (``proofs_tests/test_models_parity.py``).

- :mod:`.kinematics`: the kinematic bicycle, in highway-env's integration order;
- :mod:`.control`: ControlledVehicle / MDPVehicle low-level controllers and meta-actions;
- :mod:`.idm`: IDM (IDMVehicle) and the linear model (AggressiveVehicle, DefensiveVehicle);
- :mod:`.mobil`: MOBIL lane changes, highway-env's timer and lane-change abort rule;
- :mod:`.neighbours`: leader / follower search on the road graph (highway-env's same-lane rule);
- :mod:`.collision`: highway-env's collision rule (box overlap with look-ahead, impacts, crashes);
- :mod:`.state`: :class:`TrafficState`, the arrays of a batch of scenes;
- :mod:`.simulate`: one simulation frame of a whole road, everything above in highway-env's order.
"""

from shieldpis.models.simulate import Simulator
from shieldpis.models.state import TrafficState

__all__ = ["Simulator", "TrafficState"]
