"""Settings and constants of the nuPlan closed-loop score (care_jax.metrics.closed_loop)."""

from __future__ import annotations

import dataclasses

# collision types (nuPlan CollisionType order); 0 = no collision
NO_COLLISION, STOPPED_EGO, STOPPED_TRACK, ACTIVE_REAR, ACTIVE_FRONT, ACTIVE_LATERAL = range(6)
COLLISION_TYPES = ("none", "stopped_ego", "stopped_track", "active_rear", "active_front", "active_lateral")
# collision groups
GROUP_VRU, GROUP_VEHICLE, GROUP_OBJECT = range(3)


@dataclasses.dataclass(frozen=True)
class CLSConfig:
    """Thresholds of the sub-metrics (the devkit's yaml values). The weights of the weighted
    average live in care_jax.metrics.registry."""

    now: int = 20  # world index of SimLog step 0
    dt: float = 0.1
    # collisions
    stopped_speed: float = 0.05  # m/s, ego / track "stopped" in the collision typing
    ahead_deg: float = 30.0
    behind_deg: float = 150.0
    max_at_fault: tuple[int, int, int] = (0, 0, 1)  # VRU, vehicle, object thresholds
    drop_bicycles_when_reactive: bool = True  # nuPlan's R-CLS simulates no bicycles
    # drivable area
    dac_max_violation: float = 0.3  # m
    # driving direction
    ddc_compliance: float = 2.0  # m
    ddc_violation: float = 6.0  # m
    ddc_window_steps: int = 10  # n = int(1 s / dt): the sum runs over indices i-n ... i
    # progress
    progress_threshold: float = 2.0  # m
    min_progress_ratio: float = 0.2
    route_extension: float = 100.0  # m, the expert path is extended this far at both ends
    # TTC
    ttc_step: float = 0.1
    ttc_horizon: float = 3.0
    ttc_least: float = 0.95
    ttc_stopped_speed: float = 0.005
    # speed limit
    max_overspeed: float = 2.23  # m/s
    # comfort (strict bounds)
    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_rate: float = 0.95
    max_abs_yaw_accel: float = 1.93
    physical_lateral_accel: bool = False  # False: nuPlan's simulated lateral accel (= 0); True: v * yaw rate
    # map queries (care_jax/metrics/map_query.py): per chunk of map_rank_steps steps only the lanes /
    # drivable polygons whose bounding boxes are nearest to the chunk's ego boxes are tested (exact
    # while no untested one touches a step's ego box: `num_map_overflow`)
    map_lanes: int = 16  # containment and corner-distance tests; real maps have up to 14 lanes on one ego box
    map_drivable: int = 8
    map_rank_steps: int = 4  # the candidates are chosen (and gathered) once per this many steps
    # memory: steps per loop iteration of the map tests (whole chunks of map_rank_steps; 4 is fastest on CPU)
    map_chunk: int = 4
