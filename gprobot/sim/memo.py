"""Behavioural memoization of the batched evaluation: simulate each distinct state once.

Why it is exact.  Within one fitness case, the simulator's state after k control
periods (pose, readings, latency queue, slewed velocities, rotation sum, cycle-detection
bookkeeping) is a pure function of the start pose and the *commands* issued so far: the
program enters only through its command at each period, and every random effect is keyed
by (seed, case, step, sonar), never by program, generation or time.  A program's command
is in turn a function of what the interpreter sees (the readings and the command in
force).  So two programs that have issued the same commands so far are in the same state,
and :func:`gprobot.interpreter.execute` run on the stored readings gives each its next
command exactly as the full simulation would.  This holds for every effect of
``effects.py`` (none is keyed by anything else; ``Effect.commands_determine``); ring
timing, sonar lag, latency and acceleration limits carry state between periods, which the
table stores beside each node (``aux``).

The table (one per fitness case, kept across generations): a trie of command histories
as flat arrays.  Node m is the state at the top of one period of ``kernel.run_case``
(after its cycle-skip check): its step ``kstep``, rotation sum ``rot``, true ``pose``,
``status`` (-1 alive, else ``kernel.REASON_*``: the case ended here), the readings the
interpreter needs (``red``: 9 numbers that give the same terminal values as the 24, see
:func:`compress`), the command in force (``flags`` & 3) and whether cycle skipping has
already jumped (``flags`` & 4), and ``child[m, c]`` the node after command c (0: +w,
1: 0, 2: -w; -1 = nobody went there yet).  An individual walks from the root with THE
interpreter and simulates (``kernel`` pieces) only from the first state nobody reached.

Cycle skipping (``kernel.run_case``) is a function of the history too: Brent's saved
state sits at steps 0, 1, 3, 7, ... of the same history, and a detected cycle is a cycle
of states, so of every program that reaches them.  The walker replays Brent's
bookkeeping from the stored poses; a node created by a jump carries the jumped step.

Memory: the arrays are allocated once at a node budget (only written pages become
resident) and a case's table is emptied when full (a miss only re-simulates, results
never change).
"""
from __future__ import annotations

import threading

import numba
import numpy as np
from numba import prange

from .. import interpreter
from . import kernel, pieces
from ..fitness import case_raw_fitness

ALIVE = -1
FULL = -2          # memo_case: the table ran out of room
N_RED = 9          # what the interpreter needs of the 24 readings (see compress)
POST_JUMP = 4      # flags bit: cycle skipping has jumped in this history


@numba.njit(cache=True, nogil=True)
def compress(s, out):
    """The 9 numbers of 24 readings that fix every terminal value of the interpreter:
    the minimum of each 4-sonar group except the front-middle one (FL, FR, BL, BM, BR)
    and sonars 11..14 themselves (FM, TL, RHALT, TR; SS is the minimum of all)."""
    out[0] = min(min(s[6], s[7]), min(s[8], s[9]))
    out[1] = min(min(s[14], s[15]), min(s[16], s[17]))
    out[2] = min(min(s[2], s[3]), min(s[4], s[5]))
    out[3] = min(min(s[22], s[23]), min(s[0], s[1]))
    out[4] = min(min(s[18], s[19]), min(s[20], s[21]))
    out[5] = s[10]
    out[6] = s[11]
    out[7] = s[12]
    out[8] = s[13]


@numba.njit(cache=True, nogil=True)
def expand(r, s):
    """24 readings with the same terminal values as the ones :func:`compress` saw."""
    for j in range(4):
        s[6 + j] = r[0]
        s[14 + j] = r[1]
        s[2 + j] = r[2]
        s[18 + j] = r[4]
    s[22] = r[3]
    s[23] = r[3]
    s[0] = r[3]
    s[1] = r[3]
    s[10] = r[5]
    s[11] = r[6]
    s[12] = r[7]
    s[13] = r[8]


@numba.njit(cache=True, nogil=True)
def _cmd_index(turn):
    if turn > 0.0:
        return 0
    if turn < 0.0:
        return 2
    return 1


@numba.njit(cache=True, nogil=True)
def _cmd_value(c, turn_rate):
    if c == 0:
        return turn_rate
    if c == 2:
        return -turn_rate
    return 0.0


@numba.njit(cache=True, nogil=True)
def _alloc(child, nn, cap):
    m = nn[0]
    if m >= cap:
        return -1
    nn[0] = m + 1
    child[m, 0] = -1
    child[m, 1] = -1
    child[m, 2] = -1
    return m


@numba.njit(cache=True, nogil=True)
def _finish_node(m, world, pose, prev, k, rot, c, post, rays, rp, fx, seed, case_key, readings, scratch,
                 act, queue, has_aux, n_steps, kstep, rotn, posen, status, flags, red, aux, rbuf):
    """Fill node m for the state (pose, k, rot, command in force c): the guards, the readings
    (ring timing senses between ``prev``, the parent's pose, and ``pose``)."""
    posen[m, 0] = pose[0]
    posen[m, 1] = pose[1]
    posen[m, 2] = pose[2]
    kstep[m] = k
    rotn[m] = rot
    flags[m] = c | (POST_JUMP if post else 0)
    if k >= n_steps:
        status[m] = kernel.REASON_TIME
        return
    if kernel.in_contact(world, pose[0], pose[1], rp[kernel.RP_RADIUS]):
        status[m] = kernel.REASON_BUMP
        return
    kernel.sense(world, pose[0], pose[1], pose[2], rays, rp, fx, seed, case_key, k, readings, scratch, prev)
    if has_aux:
        aux[m, 0] = act[0]
        aux[m, 1] = act[1]
        q = queue.shape[0]
        for j in range(q):
            aux[m, 2 + 2 * j] = queue[j, 0]
            aux[m, 3 + 2 * j] = queue[j, 1]
        nb = readings.shape[0]
        for j in range(nb):
            aux[m, 2 + 2 * q + j] = readings[j]
        if aux.shape[1] >= 2 + 2 * q + 2 * nb:       # sonar lag: the held readings
            for j in range(nb):
                aux[m, 2 + 2 * q + nb + j] = scratch[nb + j]
    if readings.min() < rp[kernel.RP_ABORT]:
        status[m] = kernel.REASON_SONAR
        return
    status[m] = ALIVE
    compress(readings, rbuf)
    for j in range(N_RED):
        red[m, j] = rbuf[j]


# walker state of one (program, case) job: wf = ref pose x, y, heading, ref command, ref rotation
# sum; wi = cycle skipping still on, ref step, Brent power (kernel.cycle_check's ref and st)
W_REF_ROT = kernel.B_REF_ROT
W_SKIP, W_REF_K, W_POWER = kernel.B_SKIP, kernel.B_REF_K, kernel.B_POWER


@numba.njit(cache=True, nogil=True)
def _walk(codes, spans, start, node, wf, wi, turn_rate, child, kstep, rotn, posen, status, flags, red,
          sonar, frames, saved):
    """Follow the program through the table from ``node`` until the case ends or a state is
    missing.  Returns ``(node, c, turn, look-ups)``: c = -1 when the case ended at ``node``,
    else the command whose child is missing (``turn`` its value).  Updates the walker state."""
    looks = 0
    while status[node] == ALIVE:
        expand(red[node], sonar)
        turn, _ = interpreter.execute(codes, spans, start, sonar, _cmd_value(flags[node] & 3, turn_rate),
                                      turn_rate, frames, saved)
        c = _cmd_index(turn)
        looks += 1
        nxt = child[node, c]
        if nxt < 0:
            return node, c, turn, looks
        node = nxt
        if wi[W_SKIP]:                           # replay Brent's bookkeeping of run_case
            if flags[nxt] & POST_JUMP:
                wi[W_SKIP] = 0
            elif kstep[nxt] - wi[W_REF_K] == wi[W_POWER]:
                kernel.cycle_save(posen[nxt], _cmd_value(c, turn_rate), kstep[nxt], rotn[nxt], wf, wi)
    return node, -1, 0.0, looks


@numba.njit(cache=True, nogil=True)
def _result(i, node, dt, kind, t_limit, turn_rate, kstep, rotn, status, survival, rotation, reason, raw):
    s = kstep[node] * dt
    survival[i] = s
    rotation[i] = rotn[node]
    reason[i] = status[node]
    raw[i] = case_raw_fitness(s, rotn[node], kind, t_limit, turn_rate)


@numba.njit(cache=True, parallel=True)
def memo_walk_population(codes, spans, offsets, rp, child, kstep, rotn, posen, status, flags, red, nn,
                         survival, rotation, reason, raw, kind, jnode, wf, wi, looks):
    """Phase 1, every (program, case) in parallel, reading the tables only: a job whose
    case ends inside the table gets its result (``jnode`` = -1); the others keep the node
    of their first missing state and their walker state for phase 2."""
    n = offsets.shape[0] - 1
    n_cases = nn.shape[0]
    dt = rp[kernel.RP_DT]
    turn_rate = rp[kernel.RP_TURN_RATE]
    t_limit = rp[kernel.RP_T_LIMIT]
    for job in prange(n * n_cases):
        i = job // n_cases
        c = job % n_cases
        jnode[i, c] = 0
        if nn[c, 0] == 0:
            continue
        size = offsets[i + 1] - offsets[i]
        frames = np.empty(size + 1, dtype=np.int64)
        saved = np.empty(size + 1)
        sonar = np.empty(24)
        node, cmd, _, lk = _walk(codes, spans, offsets[i], 0, wf[i, c], wi[i, c], turn_rate, child[c],
                                 kstep[c], rotn[c], posen[c], status[c], flags[c], red[c], sonar, frames, saved)
        if cmd < 0:
            jnode[i, c] = -1
            looks[i, c] = lk
            _result(i, node, dt, kind, t_limit, turn_rate, kstep[c], rotn[c], status[c],
                    survival[:, c], rotation[:, c], reason[:, c], raw[:, c])
        else:
            jnode[i, c] = node
            looks[i, c] = lk - 1                 # phase 2 looks this one up again


@numba.njit(cache=True, nogil=True)
def memo_case(codes, spans, offsets, lo, world, pose0, rp, bearings, fx, seed, case_key, kind,
              child, kstep, rotn, posen, status, flags, red, aux, nn,
              survival, rotation, reason, raw, counts, jnode, wf, wi):
    """Phase 2 in one fitness case: programs ``lo..n-1`` with ``jnode[i] >= 0`` walk on from
    there (walker state ``wf[i]``, ``wi[i]``) and simulate what is missing, adding nodes.

    ``counts`` += (table look-ups, periods simulated, look-ups that missed).  Returns the
    first program not done: n when all are, else the one that found the table full (the
    caller empties the table and calls again from there with the jobs reset to the root).
    """
    n = offsets.shape[0] - 1
    cap = child.shape[0]
    dt = rp[kernel.RP_DT]
    n_steps = int(rp[kernel.RP_STEPS])
    turn_rate = rp[kernel.RP_TURN_RATE]
    speed = rp[kernel.RP_SPEED]
    t_limit = rp[kernel.RP_T_LIMIT]
    has_aux = aux.shape[1] > 0
    rays = kernel.ray_table(bearings, rp, fx)
    nb = bearings.shape[0]
    readings = np.empty(nb)
    scratch = np.zeros(2 * nb)
    sonar = np.empty(nb)
    rbuf = np.empty(N_RED)
    q = pieces.latency_steps(fx, dt) + 1
    queue = np.zeros((q, 2))
    act = np.zeros(2)
    pose = np.empty(3)
    prev = np.empty(3)                           # the parent's pose
    maxsize = 1
    for i in range(lo, n):
        maxsize = max(maxsize, offsets[i + 1] - offsets[i])
    frames = np.empty(maxsize + 1, dtype=np.int64)
    saved = np.empty(maxsize + 1)
    if nn[0] == 0:                               # the root: the start of the case
        m = _alloc(child, nn, cap)
        if m < 0:
            return lo
        queue[:, :] = 0.0
        act[0] = 0.0
        act[1] = kernel.initial_velocity(rp, fx)
        pose[:] = pose0
        _finish_node(m, world, pose, pose, 0, 0.0, 1, False, rays, rp, fx, seed, case_key, readings, scratch,
                     act, queue, has_aux, n_steps, kstep, rotn, posen, status, flags, red, aux, rbuf)
        counts[1] += 1
    for i in range(lo, n):
        if jnode[i] < 0:
            continue
        start = offsets[i]
        wfi = wf[i]
        wii = wi[i]
        node, c, turn, lk = _walk(codes, spans, start, jnode[i], wfi, wii, turn_rate, child, kstep, rotn,
                                  posen, status, flags, red, sonar, frames, saved)
        counts[0] += lk
        if c >= 0:
            # a state nobody reached: simulate from `node` on, adding nodes as we go
            counts[2] += 1
            pose[0] = posen[node, 0]
            pose[1] = posen[node, 1]
            pose[2] = posen[node, 2]
            k = kstep[node]
            rot = rotn[node]
            post = (flags[node] & POST_JUMP) != 0
            if has_aux:
                act[0] = aux[node, 0]
                act[1] = aux[node, 1]
                for j in range(q):
                    queue[j, 0] = aux[node, 2 + 2 * j]
                    queue[j, 1] = aux[node, 3 + 2 * j]
                for j in range(nb):
                    readings[j] = aux[node, 2 + 2 * q + j]
                if aux.shape[1] >= 2 + 2 * q + 2 * nb:
                    for j in range(nb):
                        scratch[nb + j] = aux[node, 2 + 2 * q + nb + j]
            parent = node
            while True:
                kernel.actuate(turn, speed, k, rp, fx, queue, act)
                prev[:] = pose
                kernel.move(pose, act[0], act[1], dt)
                rot += act[0] * dt
                k += 1
                k, rot, jumped = kernel.cycle_check(pose, turn, k, rot, n_steps, wfi, wii)   # as run_case
                post = post or jumped
                m = _alloc(child, nn, cap)
                if m < 0:
                    return i
                child[parent, c] = m
                _finish_node(m, world, pose, prev, k, rot, c, post, rays, rp, fx, seed, case_key, readings,
                             scratch, act, queue, has_aux, n_steps, kstep, rotn, posen, status, flags,
                             red, aux, rbuf)
                counts[1] += 1
                if status[m] != ALIVE:
                    break
                compress(readings, rbuf)
                expand(rbuf, sonar)
                turn, _ = interpreter.execute(codes, spans, start, sonar, turn, turn_rate, frames, saved)
                c = _cmd_index(turn)
                parent = m
            node = m
        _result(i, node, dt, kind, t_limit, turn_rate, kstep, rotn, status, survival, rotation, reason, raw)
    return n


@numba.njit(cache=True, parallel=True)
def memo_population(codes, spans, offsets, lo, world, starts, rp, bearings, fx, seed, kind,
                    child, kstep, rotn, posen, status, flags, red, aux, nn,
                    survival, rotation, reason, raw, counts, done, jnode, wf, wi):
    """Phase 2, the cases in parallel (a thread owns its case's table); ``done[c]`` as memo_case."""
    for c in prange(starts.shape[0]):
        if lo[c] < offsets.shape[0] - 1:
            done[c] = memo_case(codes, spans, offsets, lo[c], world, starts[c], rp, bearings, fx, seed, c,
                                kind, child[c], kstep[c], rotn[c], posen[c], status[c], flags[c], red[c],
                                aux[c], nn[c], survival[:, c], rotation[:, c], reason[:, c], raw[:, c],
                                counts[c], jnode[:, c], wf[:, c], wi[:, c])
        else:
            done[c] = lo[c]


def aux_width(fx: np.ndarray, rp: np.ndarray, n_sonars: int) -> int:
    """Per-node state beyond the pose: none when the pipeline is memoryless, else the
    slewed velocities, the latency queue and the sensing state (``kernel.sense_state_width``:
    the 24 readings, and the held ones with sonar lag)."""
    if kernel.memoryless(fx):
        return 0
    q = pieces.latency_steps(fx, rp[kernel.RP_DT]) + 1
    return 2 + 2 * q + kernel.sense_state_width(fx, n_sonars)


class MemoTable:
    """The node tables of all fitness cases (numpy arrays, emptied here when full).

    ``max_nodes`` bounds the nodes per case.  The arrays are allocated once at that
    size with ``np.empty``: the operating system backs only the pages nodes are written
    to, so resident memory grows with the nodes actually made and nothing is ever copied.
    A full table is emptied (eviction never changes a result: a later visit re-simulates).
    """

    def __init__(self, n_cases: int, aux: int, max_nodes: int):
        self.n_cases = n_cases
        self.aux_width = aux
        self.max_nodes = max(2, int(max_nodes))
        self.nn = np.zeros((n_cases, 1), dtype=np.int64)
        #: cumulative per case: table look-ups, periods simulated (nodes made), look-ups that missed
        self.counts = np.zeros((n_cases, 3), dtype=np.int64)
        self.evictions = 0
        self._lock = threading.Lock()            # one batch at a time writes the tables
        c, cap = n_cases, self.max_nodes
        self.child = np.empty((c, cap, 3), np.int32)
        self.kstep = np.empty((c, cap), np.int32)
        self.rotn = np.empty((c, cap))
        self.posen = np.empty((c, cap, 3))
        self.status = np.empty((c, cap), np.int8)
        self.flags = np.empty((c, cap), np.int8)
        self.red = np.empty((c, cap, N_RED))
        self.aux = np.empty((c, cap, aux))

    def hit_rate(self, counts=None) -> float:
        """Share of the periods a batch evaluated whose state was already in the table."""
        walked, simulated, missed = (self.counts if counts is None else counts).sum(axis=0)
        hits = walked - missed
        return float(hits / (hits + simulated)) if hits + simulated else 0.0

    @property
    def nodes(self) -> int:
        return int(self.nn.sum())

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, k).nbytes for k in ("child", "kstep", "rotn", "posen", "status", "flags",
                                                      "red", "aux"))

    @property
    def used_bytes(self) -> int:
        """Bytes of the nodes made (what is resident of the reserved ``nbytes``)."""
        return self.nodes * self.bytes_per_node(self.aux_width)

    @staticmethod
    def bytes_per_node(aux: int) -> int:
        return 3 * 4 + 4 + 8 + 3 * 8 + 1 + 1 + N_RED * 8 + aux * 8

    def evaluate(self, population, world_arrays, starts, rp, bearings, fx, seed, kind,
                 survival, rotation, reason, raw) -> None:
        """Fill the (n, C) outputs for ``population``: phase 1 walks every job in parallel,
        phase 2 simulates what is missing case by case, emptying full tables."""
        with self._lock:
            self._evaluate(population, world_arrays, starts, rp, bearings, fx, seed, kind,
                           survival, rotation, reason, raw)

    def _evaluate(self, population, world_arrays, starts, rp, bearings, fx, seed, kind,
                  survival, rotation, reason, raw) -> None:
        n, nc = len(population), self.n_cases
        jnode = np.zeros((n, nc), dtype=np.int64)
        wf = np.zeros((n, nc, 5))
        wi = np.zeros((n, nc, 3), dtype=np.int64)

        def to_root(c, rows):
            wf[rows, c, :3] = starts[c]
            wf[rows, c, 3:] = 0.0
            wi[rows, c, W_SKIP] = int(kernel.memoryless(fx))
            wi[rows, c, W_REF_K] = 0
            wi[rows, c, W_POWER] = 1

        for c in range(nc):
            to_root(c, slice(None))
        looks = np.zeros((n, nc), dtype=np.int64)
        memo_walk_population(population.codes, population.spans, population.offsets, rp, self.child,
                             self.kstep, self.rotn, self.posen, self.status, self.flags, self.red, self.nn,
                             survival, rotation, reason, raw, kind, jnode, wf, wi, looks)
        self.counts[:, 0] += looks.sum(axis=0)
        lo = np.zeros(nc, dtype=np.int64)
        done = np.zeros(nc, dtype=np.int64)
        while True:
            before = self.nn[:, 0].copy()
            memo_population(population.codes, population.spans, population.offsets, lo, world_arrays, starts,
                            rp, bearings, fx, seed, kind, self.child, self.kstep, self.rotn, self.posen,
                            self.status, self.flags, self.red, self.aux, self.nn, survival, rotation, reason,
                            raw, self.counts, done, jnode, wf, wi)
            full = [c for c in range(nc) if done[c] < n]
            if not full:
                return
            if any(done[c] == lo[c] and before[c] <= 1 for c in full):
                raise RuntimeError("the memo node budget cannot hold one fitness case")
            lo[:] = done
            for c in full:          # empty the full table; its pending jobs start again at the root
                self.nn[c, 0] = 0
                self.evictions += 1
                rows = np.arange(done[c], n)[jnode[done[c]:, c] >= 0]
                jnode[rows, c] = 0
                to_root(c, rows)
