"""The Klipper planner's rules on small cases, and the replay's drive loads and command line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from speedopt.cli import main
from speedopt.firmware import KlipperSettings, moves_from_items, plan, replay_lines
from speedopt.gcode import parse_gcode


def _plan(text: str, **kw):
    return plan(moves_from_items(parse_gcode(text.splitlines()), KlipperSettings(**kw)))


def test_single_move_is_the_analytic_trapezoid():
    # 20 mm at 100 mm/s with 2000 mm/s^2 from rest to rest: t = L / v + v / a.
    p = _plan("G92 X0 Y0 Z1\nG1 X20 Y0 F6000", max_accel=2000, minimum_cruise_ratio=0)
    assert len(p.move_d) == 1 and p.cruise_v[0] == pytest.approx(100.0, rel=1e-12)
    assert p.duration == pytest.approx(20 / 100 + 100 / 2000, rel=1e-12)
    assert p.accel_t[0] == pytest.approx(0.05, rel=1e-12) and p.decel_t[0] == pytest.approx(0.05, rel=1e-12)


def test_square_corner_and_commands_per_move():
    text = "\n".join(["G1 X0 Y0 Z1 F6000", "G1 X20 Y0", "G1 X20 Y20", "M204 S1000", "G1 X0 Y20",
                      "SET_VELOCITY_LIMIT SQUARE_CORNER_VELOCITY=8 ACCEL=4000", "G1 X0 Y0", "G1 X0 Y-20"])
    p = _plan(text, max_accel=3000, square_corner_velocity=5, minimum_cruise_ratio=0)
    # A 90-degree corner between moves of the same accel and scv is taken at exactly scv.
    assert p.end_v[1] == pytest.approx(5.0, rel=1e-9)
    np.testing.assert_array_equal(p.accel[1:], [3000, 3000, 1000, 4000, 4000])
    # The corner between the M204 S1000 move and the next: both moves' junction deviations bind,
    # the smaller (jd * accel = scv^2 (sqrt2 - 1)) is the old scv's; straight on is not limited.
    assert p.end_v[3] == pytest.approx(5.0, rel=1e-9)
    assert p.end_v[4] > 8.0


def test_retraction_stops_and_uses_the_extruder_limits():
    text = "M83\nG1 X0 Y0 Z1 F6000\nG1 X20 Y0 E1\nG1 E-1 F6000\nG1 X40 Y0\n"
    p = _plan(text, max_extrude_only_velocity=40, max_extrude_only_accel=500, minimum_cruise_ratio=0)
    assert not p.kinematic[2] and p.end_v[1] == 0 and p.start_v[3] == 0
    assert p.cruise_v[2] == pytest.approx(math.sqrt(500 * 1.0), rel=1e-12)  # triangle: 1 mm at 500 mm/s^2
    assert p.accel[2] == 500


def test_minimum_cruise_ratio_slows_zig_zags():
    zig = "G1 X0 Y0 Z1 F30000\n" + "\n".join(f"G1 X{2 * (k % 2)} Y{k * 0.2:.1f}" for k in range(1, 40))
    fast = _plan(zig, minimum_cruise_ratio=0).duration
    slow = _plan(zig, minimum_cruise_ratio=0.5).duration
    assert slow > 1.05 * fast


ZIGZAG = "\n".join(["G21", "G90", "M83", "G1 X-10 Y-10 Z0.3 F6000"] +
                   [f"G1 X{10 if k % 2 else -10} Y{-10 + 2 * k} E0.8" for k in range(1, 10)])


def test_replay_loads_grow_with_acceleration_and_cross_the_limit():
    gentle = replay_lines(ZIGZAG.splitlines(), KlipperSettings(max_accel=1000, minimum_cruise_ratio=0))
    hard = replay_lines(ZIGZAG.splitlines(), KlipperSettings(max_accel=200000, max_velocity=2000,
                                                             minimum_cruise_ratio=0), ignore_feed=True)
    # Quasi-static at 1000 mm/s^2: a few newtons, nothing above any limit.
    assert max(gentle.peak_force_N) < 10 and all(v == 0 for v in gentle.time_above.values())
    # 200 m/s^2 asks far more than the 20 N drives have, for a real share of the time.
    assert max(hard.peak_force_N) > 20 and hard.time_above["force"] > 0.05
    assert hard.motion_time_s < gentle.motion_time_s
    assert gentle.max_corner_jump_mm_s > 0


def test_replay_command_line(tmp_path, capsys):
    f = tmp_path / "zig.gcode"
    f.write_text(ZIGZAG + "\n")
    assert main(["replay", str(f), "--accel", "5000", "--square-corner-velocity", "8", "--minimum-cruise-ratio",
                 "0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["settings"]["max_accel"] == 5000 and out["moves"] == 10
    assert out["duration_s"] > 0 and len(out["peak_force_N"]) == 4
    assert main(["replay", str(f)]) == 0
    assert "corner velocity jump" in capsys.readouterr().out
    assert main(["replay", str(tmp_path / "missing.gcode")]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["replay", str(f), "--square-corner-velocity", "-1"])
    assert exc.value.code == 2


def test_replay_in_pieces_is_the_replay_in_one(monkeypatch):
    """The planner rows gathered in small blocks and the samples evaluated a few phases at a time
    (what bounds the replay's memory on a long print) give the same table, samples, peaks and
    shares as one block and one piece."""
    import speedopt.firmware.klipper as klipper
    import speedopt.firmware.replay as replay
    from speedopt.retime import RetimeOptions

    text = ZIGZAG.replace("F6000", "F30000")
    lines = text.splitlines() + [f"G1 X{10 - i % 2 * 20} Y{-10 + i} E0.5" for i in range(40)]
    opts = RetimeOptions()
    hard = KlipperSettings(max_accel=60000.0, max_velocity=5000.0)  # loads past the limits somewhere
    whole_table = moves_from_items(parse_gcode(lines, "z.gcode"), hard)
    whole = replay.replay_plan(plan(whole_table), opts.machine, opts.limits)
    monkeypatch.setattr(klipper, "ROW_BLOCK", 3)
    monkeypatch.setattr(replay, "CHUNK", 50)
    table = moves_from_items(parse_gcode(lines, "z.gcode"), hard)
    for name in ("start", "end", "theta", "speed", "accel", "stop_before", "line"):
        np.testing.assert_array_equal(getattr(table, name), getattr(whole_table, name))
    pieces = list(replay._sample_chunks(plan(table), replay.MAX_STEP, replay.CHUNK))
    assert len(pieces) > 5
    one = replay.phase_samples(plan(table))
    for key, values in one.items():
        np.testing.assert_array_equal(np.concatenate([p[key] for p in pieces]), values)
    parts = replay.replay_plan(plan(table), opts.machine, opts.limits)
    assert parts.samples == whole.samples and parts.peak_force_N == whole.peak_force_N
    assert parts.peak_ratio == whole.peak_ratio
    assert whole.time_above["force"] > 0  # the shares are summed piece by piece: equal to rounding
    for name, share in whole.time_above.items():
        assert parts.time_above[name] == pytest.approx(share, rel=1e-12, abs=1e-15)


def test_table_is_the_same_without_the_readers_shared_positions():
    """The reader hands a move's end on as the next move's start (one tuple) and moves_from_items
    then skips its position test; moves built apart (fresh tuples, as another reader or a test
    makes them) give the same table, across G92 shifts, arcs, F-only, A-only and E-only moves and
    toolhead commands."""
    import dataclasses

    from speedopt.gcode import Move

    text = ("G1 X10 Y0 Z0.2 F3000\nG1 X20 E1\nG1 F1200\nM204 S2500\nG2 X30 Y10 I0 J10 E2\nG92 X0 Y0 E0\n"
            "G1 X5 Y5 E.5\nG1 A20\nG1 E-.8 F2100\nSET_VELOCITY_LIMIT ACCEL=7000 SQUARE_CORNER_VELOCITY=8\n"
            "G1 E0 F2100\nG1 X0 Y0.0000000001\nG91\nG1 X1 Y1 E.1\nG90\nG1 X-3 Y-4 Z1 F9000")
    items = list(parse_gcode(text.splitlines()))
    apart = [dataclasses.replace(m, start=tuple(list(m.start)), end=tuple(list(m.end))) if isinstance(m, Move)
             else m for m in items]
    assert any(b.start is a.end for a, b in zip(items, items[1:]) if isinstance(a, Move) and isinstance(b, Move))
    for settings in (KlipperSettings(), KlipperSettings(lookahead="legacy", max_accel=5000)):
        shared, fresh = moves_from_items(items, settings), moves_from_items(apart, settings)
        assert len(shared) > 8
        for name in ("start", "end", "theta", "speed", "max_velocity", "accel", "junction_deviation",
                     "smoothing_accel", "stop_before", "line"):
            np.testing.assert_array_equal(getattr(shared, name), getattr(fresh, name))


def _random_plan(seed: int, n: int, *, span: float, a_every: int, a_span: float, feeds: tuple[float, float],
                 retract_every: int, max_accel: float):
    """Klipper's plan of n random extruding moves within +-span mm, every a_every-th turning A
    (within +-a_span degrees), every retract_every-th followed by an extrude-only retraction."""
    rng = np.random.default_rng(seed)
    lines = ["G21", "G90", "M83", "G1 X0 Y0 Z0.3 F6000"]
    for i in range(n):
        x, y = rng.uniform(-span, span, size=2)
        lines.append(f"G1 X{x:.3f} Y{y:.3f} A{rng.uniform(-a_span, a_span) if i % a_every == 0 else 0:.3f} "
                     f"E{rng.uniform(0, 1):.4f} F{rng.uniform(*feeds):.0f}")
        if i % retract_every == 0:
            lines.append("G1 E-0.8 F2400")  # extrude only
    return plan(moves_from_items(parse_gcode(lines, "random.gcode"), KlipperSettings(max_accel=max_accel)))


@pytest.mark.parametrize("chunk", [20_000, 37])
def test_compiled_sampling_is_the_numpy_sampling(monkeypatch, chunk):
    """The compiled sampling (replay_kernel.c) gives the tip states and weights of _samples and
    _tip_states bit for bit (signs of zeros included), in pieces or in one, on moves that turn A,
    extrude only, and reverse, with an offset; the replay's figures are then the same too."""
    import speedopt.firmware.replay as replay
    from speedopt.retime import RetimeOptions

    if replay.replay_kernel() is None:
        pytest.skip("no C compiler")
    p = _random_plan(3, 60, span=20, a_every=3, a_span=5, feeds=(600, 12000), retract_every=10, max_accel=20000.0)
    offset = (0.001, -0.0025, 0.0)
    monkeypatch.setattr(replay, "CHUNK", chunk)
    compiled = list(replay._state_chunks(p, replay.MAX_STEP, chunk, offset))
    opts = RetimeOptions()
    fast = replay.replay_plan(p, opts.machine, opts.limits, offset)
    monkeypatch.setenv("SPEEDOPT_REPLAY_KERNEL", "0")
    reference = list(replay._state_chunks(p, replay.MAX_STEP, chunk, offset))
    assert len(compiled) == len(reference) >= (1 if chunk > 1000 else 5)
    for (tips, weight), (ref_tips, ref_weight) in zip(compiled, reference, strict=True):
        assert np.array_equal(weight, ref_weight)
        for a, b in zip(tips, ref_tips, strict=True):
            assert a.shape == b.shape and np.array_equal(a, b) and np.array_equal(np.signbit(a), np.signbit(b))
    assert np.ptp(np.concatenate([t[0][:, 3] for t, _ in compiled])) > 0  # A turned
    assert fast.as_json() == replay.replay_plan(p, opts.machine, opts.limits, offset).as_json()


@pytest.mark.parametrize("lookahead", ["current", "legacy"])
def test_table_toolhead_values_follow_the_commands_row_by_row(lookahead):
    """moves_from_items reads M204 lines by their acceleration and reuses the toolhead's values
    per acceleration until another command may change them: every row still has the values
    apply_command's state gives when its move is queued, through M204 S, P/T, none, lower case
    and comments, between SET_VELOCITY_LIMIT changes and flushes."""
    from speedopt.firmware.klipper import _ToolheadState, apply_command
    from speedopt.gcode.reader import Passthrough

    accels = ["M204 S2500", "M204 S4000 ; fast", "M204 P3000 T2000", "M204", "m204 S1200", "M204 S2500"]
    lines = ["G21", "G90", "M83", "G1 X0 Y0 Z0.3 F6000"]
    for i in range(48):
        lines.append(accels[i % len(accels)])
        if i % 11 == 5:
            lines.append(f"SET_VELOCITY_LIMIT VELOCITY={300 + i} SQUARE_CORNER_VELOCITY={3 + i % 4} "
                         f"MINIMUM_CRUISE_RATIO=0.{i % 7} ACCEL_TO_DECEL={900 + 10 * i}")
        if i % 13 == 7:
            lines.append("G4 P10")
        lines.append(f"G1 X{(i % 5) * 3.5} Y{(i % 3) * 4.25} E0.1")
    settings = KlipperSettings(lookahead=lookahead, max_accel=3000)
    items = list(parse_gcode(lines, "t.gcode"))
    table = moves_from_items(items, settings)
    st = _ToolheadState(settings.max_velocity, settings.max_accel, settings.square_corner_velocity,
                        settings.minimum_cruise_ratio, 0.5 * settings.max_accel)
    expected = []
    for item in items:
        if isinstance(item, Passthrough):
            if item.command:
                apply_command(st, item)
        elif item.start != item.end or item.e_delta != 0:  # (no arcs here: one row per such move)
            expected.append((st.max_velocity, st.max_accel, st.junction_deviation(),
                             st.smoothing_accel(lookahead == "legacy")))
    got = np.column_stack([table.max_velocity, table.accel, table.junction_deviation, table.smoothing_accel])
    assert len(set(table.accel.tolist())) >= 4 and len(set(table.max_velocity.tolist())) >= 4
    np.testing.assert_array_equal(got, np.array(expected))


@pytest.mark.parametrize("chunk", [20_000, 300])
def test_compiled_loads_are_the_numpy_loads(monkeypatch, chunk):
    """replay_loads (replay_kernel.c) gives replay_plan's peaks and time shares above every limit
    bit for bit, with limits low enough that each is exceeded over many samples (numpy's pairwise
    sums of the weights, long and short), in pieces or in one."""
    import dataclasses

    import speedopt.firmware.replay as replay
    from speedopt.retime import RetimeOptions

    if replay.replay_kernel() is None:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(11)
    lines = ["G21", "G90", "M83", "G1 X0 Y0 Z0.3 F6000"]
    for _ in range(80):
        x, y = rng.uniform(-25, 25, size=2)
        lines.append(f"G1 X{x:.3f} Y{y:.3f} E{rng.uniform(0, 1):.4f} F{rng.uniform(1200, 18000):.0f}")
    p = plan(moves_from_items(parse_gcode(lines, "l.gcode"), KlipperSettings(max_accel=15000.0)))
    opts = RetimeOptions()
    ml = opts.machine.limits
    low = dataclasses.replace(ml, force=0.4 * ml.force, power=0.1 * ml.power, velocity=0.1 * ml.velocity,
                              acceleration=0.2 * ml.acceleration)
    monkeypatch.setattr(replay, "CHUNK", chunk)
    for limits in (opts.limits, low, dataclasses.replace(low, power=None)):
        fast = replay.replay_plan(p, opts.machine, limits)
        with monkeypatch.context() as m:
            m.setenv("SPEEDOPT_REPLAY_KERNEL", "0")
            reference = replay.replay_plan(p, opts.machine, limits)
        assert repr(fast.as_json()) == repr(reference.as_json())
        if limits is low:
            assert all(0 < share < 1 for share in fast.time_above.values())


@pytest.mark.parametrize("chunk", [20_000, 300, 37])
def test_fused_replay_is_the_replay_of_the_separate_calls(monkeypatch, chunk):
    """replay_fused (samples, poses, drive states and loads a block at a time in one kernel call)
    gives the report of the separate calls (replay_samples, pose_from_tip, the drive Function,
    replay_loads) and of numpy bit for bit: pieces shorter and longer than a block, moves that
    turn A, limits exceeded over many samples, and the same error where the motion leaves the
    machine's reach."""
    import dataclasses

    import speedopt.firmware.replay as replay
    from speedopt.dynamics import dynamics_for
    from speedopt.errors import SpeedoptError
    from speedopt.retime import RetimeOptions

    opts = RetimeOptions()
    dyn = dynamics_for(opts.machine)
    dyn.evaluator("drive_states").compile_now()
    if replay.replay_kernel() is None or replay._fused_code(dyn) is None:
        pytest.skip("no C compiler")
    p = _random_plan(5, 70, span=25, a_every=4, a_span=3, feeds=(1200, 18000), retract_every=9, max_accel=15000.0)
    ml = opts.machine.limits
    low = dataclasses.replace(ml, force=0.4 * ml.force, power=0.1 * ml.power, velocity=0.1 * ml.velocity,
                              acceleration=0.2 * ml.acceleration)
    monkeypatch.setattr(replay, "CHUNK", chunk)
    offset = (0.001, -0.002, 0.0)
    for limits in (opts.limits, low, dataclasses.replace(low, velocity=None)):
        fused = replay.replay_plan(p, opts.machine, limits, offset)
        with monkeypatch.context() as m:
            m.setattr(replay, "FUSED", False)
            separate = replay.replay_plan(p, opts.machine, limits, offset)
        with monkeypatch.context() as m:
            m.setenv("SPEEDOPT_REPLAY_KERNEL", "0")
            reference = replay.replay_plan(p, opts.machine, limits, offset)
        lib = replay.replay_kernel()
        with monkeypatch.context() as m:  # a fused call that fails (its evaluation's status) falls back
            calls: list = []
            m.setattr(lib, "replay_fused", lambda *args, calls=calls: calls.append(1) or 3)
            fell_back = replay.replay_plan(p, opts.machine, limits, offset)
        assert calls and repr(fell_back.as_json()) == repr(separate.as_json())
        assert repr(fused.as_json()) == repr(separate.as_json()) == repr(reference.as_json())
        assert fused.samples > replay.FUSED_BLOCK
        if limits is low:
            assert all(0 < share < 1 for share in fused.time_above.values())
    for fused_on in (True, False):  # far out of reach: non-finite drive states, both ways
        with monkeypatch.context() as m:
            m.setattr(replay, "FUSED", fused_on)
            with pytest.raises(SpeedoptError, match="non-finite"):
                replay.replay_plan(p, opts.machine, opts.limits, (5.0, 5.0, 5.0))


def test_scanned_numbers_are_pythons_floats():
    """scan_moves' numbers (replay_kernel.c's scan_value: a short decimal as one exact division,
    strtod otherwise) are float()'s bit for bit: up to 15 digits and beyond, signs, signed zeros,
    a leading or trailing point; texts that are no number do not read."""
    import speedopt.firmware.replay as replay

    lib = replay.replay_kernel()
    if lib is None:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(8)
    texts = ["0", "-0", "+0", "-0.000", "0.", ".5", "-.5", "1.", "123456", "-999999.999999999", "999999.9999999999",
             "0.000000000000001", "0.0000000000000001", "123456789012345", "1234567890123456", "0.1", "0.3",
             "2.675", "-12.345678901234", "+7.25", "100000.000000000000001", "5e3", ".", "-", "1.2.3", "", "1-2",
             "0.30000000000000004", "9007199254740993", "12345.6789012345"]
    for _ in range(3000):
        whole = str(rng.integers(0, 10 ** rng.integers(1, 7)))
        frac = "".join(str(d) for d in rng.integers(0, 10, size=rng.integers(0, 14)))
        sign = rng.choice(["", "-", "+"])
        texts.append(f"{sign}{whole}.{frac}" if rng.random() < 0.9 else f"{sign}{whole}")
    buf = "".join(texts).encode()
    ends = np.cumsum([len(t) for t in texts]).astype(np.int64)
    starts = (ends - [len(t) for t in texts]).astype(np.int64)
    values, ok = np.zeros(len(texts)), np.zeros(len(texts), dtype=np.int64)
    lib.scan_value_probe(buf, len(texts), starts, ends, values, ok)
    for text, value, read in zip(texts, values.tolist(), ok.tolist(), strict=True):
        try:
            expected = float(text)
        except ValueError:
            assert not read, text
            continue
        assert read and math.copysign(1.0, value) == math.copysign(1.0, expected) and value == expected, text


@pytest.mark.parametrize("n", [1, 2, 7, 1000, 4099])
def test_kernel_loads_are_numpys_on_random_states(n):
    """replay_loads (replay_kernel.c) on random drive states with NaN, infinities and signed zeros:
    the column maxima of |f|, |f| |qd|, |qd|, |qdd| are numpy's (NaN where a column has one, to
    the bit) and each limit's sum is ndarray.sum of the weights of the samples above it."""
    import speedopt.firmware.replay as replay

    lib = replay.replay_kernel()
    if lib is None:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(n)
    f, qd, qdd = (rng.normal(scale=s, size=(n, 4)) for s in (10.0, 1.0, 30.0))
    weight = rng.uniform(0, 2e-3, size=n)
    for a in (f, qd, qdd):
        spots = rng.integers(0, n, size=(max(1, n // 50), 2))
        a[spots[:, 0], spots[:, 1] % 4] = rng.choice([0.0, -0.0, np.inf, -np.inf, np.nan], size=len(spots))
    if n > 1:
        f[:, 0] = rng.choice([0.0, -0.0], size=n)  # a column of signed zeros only
    bounds = np.array([12.0, 8.0, 1.2, 40.0])
    has_limit = np.array([1, 1, 0, 1], dtype=np.int64)
    table, sums, count = np.empty((4, 4)), np.full(4, -1.0), np.zeros(4, dtype=np.int64)
    lib.replay_loads(n, f, qd, qdd, weight, has_limit, bounds, table, sums, count, np.empty(4 * n))
    force, velocity = np.abs(f), np.abs(qd)
    with np.errstate(invalid="ignore"):  # (inf * 0)
        values = [force, force * velocity, velocity, np.abs(qdd)]
    expected = np.array([v.max(axis=0) for v in values])
    # (which NaN a column's maximum is does not matter: the replay stops at any)
    assert np.array_equal(table, expected, equal_nan=True)
    finite = ~np.isnan(expected)
    assert np.array_equal(np.signbit(table[finite]), np.signbit(expected[finite]))
    assert np.isnan(expected).any() if n > 100 else True
    for k, v in enumerate(values):
        over = (v > bounds[k]).any(axis=1)
        if not has_limit[k] or not over.any():
            assert count[k] == 0 and sums[k] == -1.0
        else:
            assert count[k] == over.sum() and sums[k] == weight[over].sum()
