"""The paper's synthetic language: predefined filters that describe each agent's future.

Every filter labels each step of an agent's window; runs of one label become *segments*
``(token, start, end)`` (inclusive window steps); segments ending at or before t = 0 (step
``n_past - 1``) are dropped and their starts clipped to t = 0. The description is a greedy,
non-overlapping chain: segments are taken in order of start, a segment that overlaps the
last chosen one is skipped, and among segments starting together one is chosen at random
(seeded), which imitates selective human descriptions. With ``chain="families"`` there is
one such chain per word family (speed, acceleration, turn, lane, interaction) and they are
merged in order of start, so concurrent words are all kept and the reference no longer
depends on a coin flip (``bench/recall_ceiling.py`` measures what that does to the token
recall an oracle can reach). At most ``max_tokens`` content
tokens (``Follow Agent#2`` counts two). The stored layout for a model is M = 10 slots,
``<bos>``, up to 8 content tokens, ``<eos>``, then ``<pad>`` (see :func:`description_ids`).

Filters (thresholds in :class:`SyntheticConfig`, SI units so that they hold at any ``dt``):

==================  ==========================================================================
token               rule
==================  ==========================================================================
MoveFast / MoveSlow speed (norm of the x, y displacement per second) >= ``fast_speed`` /
/ Stop              >= ``slow_speed`` / below, with hysteresis (``fast_hysteresis``,
                    ``stop_hysteresis``) so noisy tracks do not flap. The official code put
                    the time column in the norm, so Stop never fired there; we do the norm
                    over x, y only.
SpeedUp / SlowDown  the mean acceleration over the ``accel_window`` before the step and the one
                    after are both >= +``accel`` or both <= -``accel``; a window whose standard
                    deviation exceeds ``accel_std`` is noise and closes the open segment.
TurnLeft /          the same on the heading rate (heading from the motion, wrapped to +-180 deg,
TurnRight           held while the agent moves slower than ``heading_min_speed``); a turn
                    segment must also change the heading by ``turn_min_angle`` from a window
                    before it to a window after it (lane changes and jitter do not).
LaneKeep /          closest lanes: those within ``lane_tie`` metres, else the nearest. Before /
LaneChangeLeft /    after window sets that share a lane, or are linked by successors /
LaneChangeRight     predecessors (depth 2), are LaneKeep; an after-lane that is the left / right
                    neighbour (lane graph) of a before-lane is a change to that side (maps with
                    no neighbour links: the signed normal offsets decide). Steps whose closest
                    set holds an intersection lane, or whose windows hold more than
                    ``lane_window_max_lanes`` lanes, are skipped (the open label carries on);
                    a nearest lane over ``lane_max_dist`` closes the segment. A change still
                    under way where the trajectory ends (``lane_change_end_offset`` off the
                    centreline, moving to a neighbour lane) is labelled at the last step.
                    Without a map no lane token is produced.
Follow Agent#k      the other agent is ahead (``follow_min_gap`` .. ``follow_max_gap``) on the
                    target's path: on a lane the target occupies at that step or later (or a
                    successor of its last lane, ``follow_successor_depth``) when there is a
                    map, or within ``follow_lateral`` of the target's own later trajectory (the
                    paper's path overlap), or, without a map, within ``follow_lateral`` of the
                    target's heading line, ahead by more than twice that offset and heading
                    within ``follow_max_heading_diff``; the nearest such agent only (the
                    immediate leader); for at least ``follow_min_duration``.
Yield Agent#k       paths meet (within ``yield_buffer``, or cross), the other agent reaches the
                    meeting area more than ``yield_time_gap`` before the target, both approach
                    from more than ``yield_prefix`` away, the other agent starts more than
                    ``yield_initial_distance`` from the target's approach, and the target slows
                    on its approach (drops by ``yield_min_slowdown`` or nearly stops), slowest
                    (within ``yield_stop_speed`` of its least speed) at most ``yield_wait_lag``
                    after the other reaches the area (it waits for the other, rather than
                    slowing for its own turn after it passed); an other that reaches the
                    area only on its extension, past its last observed step, must still
                    be moving then (at ``yield_stop_speed`` on average over its last
                    ``yield_other_moving`` seconds: one standing at a red light has not
                    passed first, whatever its extrapolated path says). Paths
                    are the window trajectories at ``yield_time_step`` (with each track's
                    first and last observed points, sampled or not); with a map, at a
                    junction they are extended along the lane graph (``yield_extend`` metres,
                    arrival times extrapolated) because the meeting area often lies beyond
                    the window's end: from the lane under the agent's end (start) point that
                    runs within ``yield_lane_heading`` of its heading (in a junction the
                    nearest lane is often another connection's) through unique successors
                    (predecessors), where that chain holds a junction lane, so also from a
                    lane leading into one. Where the target's lane forks ahead (a vehicle
                    at the stop line: its way on is not known yet), ``yield_fork="any"``
                    extends its path along each way on and needs one to meet the other's as
                    above ("every": each; "stop": the path ends at the fork). The
                    segment runs from the other agent's arrival to the target's.
==================  ==========================================================================

Trajectories with fewer than ``min_valid_fraction`` valid steps, not observed at t = 0,
moving less than ``min_displacement`` from first to last valid point, or whose future
segments reverse between opposite meanings (left/right, up/down) more than
``max_reversals`` times get no description. ``Agent#k`` is the other agent's slot (k - 1)
in :func:`nlcap.data.select_agents` (scene, 4); references to agents outside the selection
are dropped before the chain is built.

Everything runs vectorised with numpy over all agents of many scenes at once (scenes are
grouped by ``(n_steps, n_past, dt)`` and processed in chunks of ``chunk_scenes``).
The random tie-break is a hash of (seed, scenario id, agent, segment), so a scene's
description does not depend on which other scenes share its batch.

The dataset column written by ``nlcap annotate`` is ``descriptions``: per scene, a list over
ALL scene agents (scene order, ``scene.track_ids``) of a list of content-token strings
(no specials); an empty list means no description.

The package, by concern (each module's docstring says more):

=============  ===============================================================================
module         holds
=============  ===============================================================================
``config``     token codes, word families, :class:`SyntheticConfig` (every threshold, in SI units)
``api``        :func:`describe`, :func:`annotate`, :func:`annotate_dataset` (forked workers),
               :class:`Annotation`, :func:`description_stats`, :func:`description_ids`
``chunk``      a chunk of scenes as flat per-agent arrays; the per-chunk pipeline, with the
               speed, acceleration and turn filters inline; the oscillation rule; the chain
``ops``        vectorised helpers: windowed means, runs, group reductions, distances, hashing
``lanes``      LaneKeep / LaneChange*: nearest lanes per step, the lane graph, lane relations
``follow``     agent pairs and Follow
``paths``      paths for Yield (lanes under an agent, chains along the graph, extensions) and
               the block-culled path tests that Follow uses too
``yielding``   Yield
=============  ===============================================================================

Adding a filter: it reads the chunk's flat arrays (:class:`chunk._Chunk`) in
:func:`chunk._annotate_chunk`, and either labels every step (an ``[agents, steps]`` array
of token codes, turned into segments by ``add_runs`` there) or, for a word about another
agent, returns segments ``(agent, start, end, token code, other agent's index in its
scene)`` in window steps, as :func:`follow._follow` and :func:`yielding._yield` do. A pair
filter joins the ``(_follow, _yield)`` tuple there. A new word also needs: its code in
:data:`config.SEGMENT_TOKENS` and its place in :data:`nlcap.vocab.base.SYNTHETIC_WORDS`;
its family in :data:`config.FAMILIES` (otherwise ``chain="families"`` counts it with the
speed words); its opposite in :data:`config.OPPOSITES` if it has one (the oscillation
rule); and its thresholds in :class:`config.SyntheticConfig`, in SI units.
"""

from .api import (
    Annotation, annotate, annotate_dataset, describe, description_ids, description_stats,
)
from .config import (
    CHAINS, FAMILIES, LANE_TOKENS, OPPOSITES, REASONS, SEGMENT_TOKENS, TOK, YIELD_FORKS,
    SyntheticConfig, window_steps,
)

__all__ = [
    "Annotation", "annotate", "annotate_dataset", "describe", "description_ids",
    "description_stats", "CHAINS", "FAMILIES", "LANE_TOKENS", "OPPOSITES", "REASONS",
    "SEGMENT_TOKENS", "TOK", "YIELD_FORKS", "SyntheticConfig", "window_steps",
]
