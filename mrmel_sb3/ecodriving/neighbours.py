"""Neighbours of the controlled vehicles, found in numpy from every vehicle's lane and position.

The leader is searched along the vehicle's route: ahead on the own lane, else the last vehicle of the
next one or two lanes (through the junction, towards the vehicle's exit), within :data:`FAR_GAP`. The
follower is on the own lane; leader and follower of the left and right lanes of the same edge complete the
six neighbours of IntersectionZoo's observation. One lexsort of all vehicles by (lane, position) and
``searchsorted`` per target lane replace SUMO's per-vehicle leader queries (measured several times
faster than ``getLeader``).
"""

from __future__ import annotations

import numpy as np

from mrmel_sb3.ecodriving.experts import _clip
from mrmel_sb3.ecodriving.network import NetTables
from mrmel_sb3.ecodriving.observation import FAR_GAP
from mrmel_sb3.ecodriving.vehicles import VehicleState


def find_neighbours(
    tables: NetTables,
    state: VehicleState,
    row_length: np.ndarray,
    idx: np.ndarray,
    exit_codes: np.ndarray,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Leader, follower and side-lane leader/follower of some vehicles, from all vehicles' lane positions.

    The own, left and right target lanes are searched in one batch (3 x the vehicles): the same
    element-wise arithmetic as one search per lane, fewer numpy calls.

    :param tables: network tables
    :param state: state of every vehicle in the network
    :param row_length: vehicle length by row (m)
    :param idx: indices into ``state`` of the vehicles whose neighbours are wanted
    :param exit_codes: their exit codes (for the leader through the junction)
    :return: neighbour name -> (bumper-to-bumper gaps, speeds), missing: (:data:`FAR_GAP`, 0)
    """
    all_lanes = state.lanes
    all_pos = state.pos
    all_speed = state.speed
    all_rows = state.rows
    lanes = all_lanes[idx]
    pos = all_pos[idx]
    length = row_length[all_rows]
    order = np.lexsort((all_pos, all_lanes))
    s_lanes = all_lanes[order]
    s_pos = all_pos[order]
    key_scale = 1e5  # lane positions are < 100 km
    s_key = s_lanes * key_scale + s_pos
    ego_len = length[idx]
    t = tables
    m = len(idx)
    n_sorted = len(s_key)
    safe = np.maximum(lanes, 0)
    valid = lanes >= 0
    # target lanes: own, left, right (-1: none)
    tl = np.concatenate([lanes, np.where(valid, t.lane_left[safe], -1), np.where(valid, t.lane_right[safe], -1)])
    pos3 = np.concatenate([pos, pos, pos])
    q = tl * key_scale + pos3
    hi = s_key.searchsorted(q, side="right")
    lo = s_key.searchsorted(q, side="left") - 1  # the vehicle just behind (on the own lane: behind the ego)
    valid3 = tl >= 0
    # followers of the three target lanes
    lo_c = np.maximum(lo, 0)
    fol_ok = valid3 & (lo >= 0) & (s_lanes[lo_c] == tl)
    fi = order[lo_c]
    fol_gap = _clip(
        np.where(fol_ok, pos3 - np.concatenate([ego_len, ego_len, ego_len]) - all_pos[fi], FAR_GAP), 0.0, FAR_GAP
    )
    fol_sp = np.where(fol_ok, all_speed[fi], 0.0)
    # leaders of the side lanes: the first vehicle strictly ahead
    hs, ts, ps = hi[m:], tl[m:], pos3[m:]
    hi_c = np.minimum(hs, n_sorted - 1)
    lead_ok = valid3[m:] & (hs < n_sorted) & (s_lanes[hi_c] == ts)
    li = order[hi_c]
    lead_gap = _clip(np.where(lead_ok, all_pos[li] - length[li] - ps, FAR_GAP), 0.0, FAR_GAP)
    lead_sp = np.where(lead_ok, all_speed[li], 0.0)
    return {
        "leader": _leader(
            t, exit_codes, lanes, pos, hi[:m], order, s_lanes, s_key, all_pos, all_speed, length, key_scale
        ),
        "follower": (fol_gap[:m], fol_sp[:m]),
        "left_leader": (lead_gap[:m], lead_sp[:m]),
        "left_follower": (fol_gap[m : 2 * m], fol_sp[m : 2 * m]),
        "right_leader": (lead_gap[m:], lead_sp[m:]),
        "right_follower": (fol_gap[2 * m :], fol_sp[2 * m :]),
    }


def _leader(
    t: NetTables,
    exit_code: np.ndarray,
    lanes: np.ndarray,
    pos: np.ndarray,
    hi: np.ndarray,
    order: np.ndarray,
    s_lanes: np.ndarray,
    s_key: np.ndarray,
    all_pos: np.ndarray,
    all_speed: np.ndarray,
    length: np.ndarray,
    key_scale: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Leader along the route: ahead on the own lane, else the last vehicle of the next two lanes."""
    n_sorted = len(s_key)
    m = len(lanes)
    if n_sorted == 0 or m == 0:
        return np.full(m, FAR_GAP), np.zeros(m)
    valid = lanes >= 0
    hi_c = np.minimum(hi, n_sorted - 1)
    same = valid & (hi < n_sorted) & (s_lanes[hi_c] == lanes)
    li = order[hi_c]
    gap = np.where(same, all_pos[li] - length[li] - pos, np.inf)
    speed = np.where(same, all_speed[li], 0.0)
    ahead = np.where(valid, t.lane_length[np.maximum(lanes, 0)] - pos, 0.0)  # to the end of the own lane
    lane = lanes
    todo = valid & ~same
    for _ in range(2):  # a junction crossing is one or two internal lanes
        lane = np.where(todo & (lane >= 0), t.next_lane[np.maximum(lane, 0), exit_code], -1)
        todo &= lane >= 0
        if not todo.any():
            break
        first = np.searchsorted(s_key, lane * key_scale - 1.0, side="left")
        f_c = np.minimum(first, n_sorted - 1)
        found = todo & (first < n_sorted) & (s_lanes[f_c] == lane)
        fi = order[f_c]
        gap = np.where(found, ahead + all_pos[fi] - length[fi], gap)
        speed = np.where(found, all_speed[fi], speed)
        ahead = ahead + np.where(todo, t.lane_length[np.maximum(lane, 0)], 0.0)
        todo &= ~found & (ahead < FAR_GAP)
    missing = ~np.isfinite(gap) | (gap >= FAR_GAP)
    return np.where(missing, FAR_GAP, np.maximum(gap, 0.0)), np.where(missing, 0.0, speed)
