"""Scenario recipes: for each of the 14 nuPlan types, a map, the expert ego, traffic and events.

`make_scene(rng, scenario_type, opts)` returns a `Scene` (map, vehicle specs with the ego first,
pedestrians, static objects, light schedule). Each recipe draws its own human-like variation
(ego headway, comfort, desired speed, lateral-acceleration taste) and risky moments (hard-braking
leads, cut-ins, pedestrians stepping out, turns across oncoming traffic) with probabilities
from `opts` so that they are frequent in the data.
"""

from __future__ import annotations

from care_jax.data.synthetic.intersection_scenes import intersection_scene
from care_jax.data.synthetic.road_scenes import road_scene
from care_jax.data.synthetic.scene_parts import Scene

__all__ = ["Scene", "make_scene"]

# ---------------------------------------------------------------------------------------------
# dispatch
# ---------------------------------------------------------------------------------------------


def make_scene(rng, scenario_type: str, T: int, opts) -> Scene:
    st = scenario_type
    if st == "starting_left_turn":
        return intersection_scene(rng, T, opts, "L", "start_red" if rng.random() < 0.6 else "approach", st)
    if st == "starting_right_turn":
        return intersection_scene(rng, T, opts, "R", "start_red" if rng.random() < 0.6 else "approach", st)
    if st == "starting_straight_traffic_light_intersection_traversal":
        return intersection_scene(rng, T, opts, "S", "start_red" if rng.random() < 0.5 else "approach", st)
    if st == "stopping_with_lead" and rng.random() < 0.5:
        return intersection_scene(rng, T, opts, str(rng.choice(["S", "L", "R"])), "stop_lead", st)
    if st == "stationary_in_traffic" and rng.random() < 0.5:
        return intersection_scene(rng, T, opts, str(rng.choice(["S", "S", "L", "R"])), "queue", st)
    if st == "waiting_for_pedestrian_to_cross" and rng.random() < 0.4:
        return intersection_scene(rng, T, opts, str(rng.choice(["R", "S"])), "approach", st)
    if st == "near_multiple_vehicles" and rng.random() < 0.3:
        return intersection_scene(rng, T, opts, str(rng.choice(["S", "L", "R"])), "start_red", st)
    return road_scene(rng, T, opts, st)
