"""Multi-slicer corpus: slice models with PrusaSlicer, CuraEngine and Slic3r over a matrix of
settings, re-time every file with ``speedopt retime`` and check it independently of the timing
code (:mod:`benchmarks.corpus_checks`).

    python -m benchmarks.corpus [--only NAME ...] [--limit N] [--install] [--work DIR]

The slicers come from Debian (``--install`` runs ``apt-get update`` once and installs
prusa-slicer, cura-engine, slic3r and cura -- the last brings the printer definitions CuraEngine
needs); a missing slicer skips its cases.  Models are PrusaSlicer's bundled shapes (scaled down)
and simple shapes written here as STL (box, cylinder, cone, star prism, an overhang wedge).
Every object is centred on the machine origin, which is the G-code origin, so that it lies in
the reference machine's printable disc (``[workspace]`` radius 90 mm); a file whose print is
still off centre is re-timed with ``--offset``.  Slicing and re-timing run one process at a
time under ``nice -n 10`` (the machine is shared).

Prints a table (file, slicer, moves, exit, pass/fail, fallbacks, moves/s) and writes
``benchmarks/corpus.json`` and ``benchmarks/CORPUS.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from itertools import zip_longest
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SHAPES = Path("/usr/share/PrusaSlicer/shapes")
CURA_DEFS = Path("/usr/share/cura/resources/definitions")
CURA_EXTRUDERS = Path("/usr/share/cura/resources/extruders")
BED = "-90x-90,90x-90,90x90,-90x90"  # PrusaSlicer/Slic3r bed around the origin (mm)
NICE = ["nice", "-n", "10"]
SLICE_TIMEOUT_S = 600
RETIME_TIMEOUT_S = 1800


# --- models ------------------------------------------------------------------------------------

def _facets_prism(outline: list[tuple[float, float]], z0: float, z1: float,
                  top: list[tuple[float, float]] | None = None) -> list[tuple]:
    """Triangles of a prism (or frustum, when ``top`` is given) over a convex-or-star outline
    (counter-clockwise), fanned from its centroid."""
    top = top or outline
    n = len(outline)
    cx = sum(p[0] for p in outline) / n
    cy = sum(p[1] for p in outline) / n
    tx = sum(p[0] for p in top) / n
    ty = sum(p[1] for p in top) / n
    tris = []
    for i in range(n):
        a, b = outline[i], outline[(i + 1) % n]
        ta, tb = top[i], top[(i + 1) % n]
        tris.append(((cx, cy, z0), (b[0], b[1], z0), (a[0], a[1], z0)))  # bottom, facing down
        tris.append(((tx, ty, z1), (ta[0], ta[1], z1), (tb[0], tb[1], z1)))  # top, facing up
        tris.append(((a[0], a[1], z0), (b[0], b[1], z0), (tb[0], tb[1], z1)))
        tris.append(((a[0], a[1], z0), (tb[0], tb[1], z1), (ta[0], ta[1], z1)))
    return tris


def _circle(r: float, n: int = 64) -> list[tuple[float, float]]:
    return [(r * math.cos(2 * math.pi * k / n), r * math.sin(2 * math.pi * k / n)) for k in range(n)]


def _star(r_out: float, r_in: float, points: int = 5) -> list[tuple[float, float]]:
    out = []
    for k in range(2 * points):
        r = r_out if k % 2 == 0 else r_in
        a = math.pi * k / points + math.pi / 2
        out.append((r * math.cos(a), r * math.sin(a)))
    return out


def _leaning(half: float, height: float) -> list[tuple]:
    """A square prism sheared along x by its height: one side overhangs 45 degrees."""
    square = [(-half, -half), (half, -half), (half, half), (-half, half)]
    top = [(x + height, y) for x, y in square]
    return _facets_prism([(x - height / 2, y) for x, y in square], 0.0, height,
                         [(x - height / 2, y) for x, y in top])


def _write_stl(path: Path, tris: list[tuple]) -> Path:
    lines = ["solid speedopt"]
    for a, b, c in tris:
        ux, uy, uz = (b[i] - a[i] for i in range(3))
        vx, vy, vz = (c[i] - a[i] for i in range(3))
        nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
        norm = math.sqrt(nx * nx + ny * ny + nz * nz) or 1.0
        lines.append(f"facet normal {nx / norm:.6e} {ny / norm:.6e} {nz / norm:.6e}")
        lines.append("outer loop")
        lines.extend(f"vertex {p[0]:.6f} {p[1]:.6f} {p[2]:.6f}" for p in (a, b, c))
        lines.append("endloop")
        lines.append("endfacet")
    lines.append("endsolid speedopt")
    path.write_text("\n".join(lines) + "\n")
    return path


def make_models(folder: Path) -> dict[str, Path]:
    """Simple STL shapes (mm), small so that the corpus re-times in minutes."""
    folder.mkdir(parents=True, exist_ok=True)
    square = [(-7.5, -7.5), (7.5, -7.5), (7.5, 7.5), (-7.5, 7.5)]
    models = {
        "box15": _facets_prism(square, 0.0, 4.0),
        "cylinder": _facets_prism(_circle(8.0), 0.0, 4.0),
        "cone": _facets_prism(_circle(9.0), 0.0, 6.0, _circle(3.0)),
        "star": _facets_prism(_star(10.0, 5.0), 0.0, 5.0),
        "hexvase": _facets_prism(_circle(9.0, 6), 0.0, 6.0),
        "overhang": _leaning(5.0, 6.0),
        "tall": _facets_prism([(-3, -3), (3, -3), (3, 3), (-3, 3)], 0.0, 12.0),
    }
    return {name: _write_stl(folder / f"{name}.stl", tris) for name, tris in models.items()}


# --- cases ---------------------------------------------------------------------------------------

@dataclass
class Case:
    name: str
    slicer: str  # "prusa", "cura" or "slic3r"
    models: list[str]  # names from make_models, or "shape:NAME" for a PrusaSlicer shape
    options: list[str] = field(default_factory=list)
    scale: float = 1.0
    retime: list[str] = field(default_factory=list)  # extra `speedopt retime` options


PRUSA_COMMON = ["--skirts", "1", "--skirt-distance", "3", "--first-layer-height", "0.3"]
# PrusaSlicer 2.5 has no Klipper flavour: Klipper profiles use marlin2 with start G-code like this
# (no POLYGON=[[...]]: PrusaSlicer reads [...] as a placeholder).
KLIPPER_START = ("PRINT_START BED=60 EXTRUDER=200\\nSET_PRESSURE_ADVANCE ADVANCE=0.04\\n"
                 "EXCLUDE_OBJECT_DEFINE NAME=box_0 CENTER=0,0\\nEXCLUDE_OBJECT_START NAME=box_0\\n"
                 "G1 Z5 F5000")
CURA_START = "G28 ;Home\\nG92 E0\\nG1 Z2.0 F3000"
# Cura's Creality end G-code, kept inside the printable region (the original parks at Y235).
CURA_END = ("G91\\nG1 E-2 Z0.2 F2400\\nG1 X5 Y5 F3000\\nG1 Z10\\nG90\\nG1 X0 Y0\\nM106 S0\\nM104 S0\\n"
            "M140 S0\\nM84 X Y E ;Disable all steppers but Z")


def cases() -> list[Case]:
    p, c, s = "prusa", "cura", "slic3r"
    out = [
        # PrusaSlicer 2.5: perimeters, infill, features, flavours
        Case("prusa-box-arachne-gyroid", p, ["box15"], ["--perimeter-generator", "arachne",
                                                         "--fill-pattern", "gyroid"]),
        Case("prusa-box-classic-honeycomb", p, ["box15"], ["--perimeter-generator", "classic", "--fill-pattern",
                                                             "honeycomb"]),
        Case("prusa-cylinder-grid-ironing", p, ["cylinder"], ["--fill-pattern", "grid", "--ironing",
                                                               "--ironing-type", "top"]),
        Case("prusa-star-vase", p, ["star"], ["--spiral-vase", "--perimeters", "1", "--top-solid-layers", "0",
                                               "--fill-density", "0"]),
        Case("prusa-hex-vase", p, ["hexvase"], ["--spiral-vase", "--perimeters", "1", "--top-solid-layers", "0",
                                                 "--fill-density", "0"]),
        Case("prusa-cone-zhop-wipe", p, ["cone"], ["--retract-lift", "0.4", "--wipe", "--retract-before-wipe", "50%"]),
        Case("prusa-box-firmware-retract", p, ["box15"], ["--use-firmware-retraction", "--gcode-flavor", "marlin2"]),
        Case("prusa-plate-3-objects", p, ["box15", "cylinder", "star"], ["--fill-pattern", "grid"], scale=0.7),
        Case("prusa-plate-sequential", p, ["box15", "cylinder"], ["--complete-objects", "--extruder-clearance-radius",
                                                                   "10", "--extruder-clearance-height", "5"],
             scale=0.7),
        Case("prusa-box-layer008", p, ["box15"], ["--layer-height", "0.08", "--first-layer-height", "0.2"],
             scale=0.6),
        Case("prusa-box-nozzle08", p, ["box15"], ["--nozzle-diameter", "0.8", "--layer-height", "0.4",
                                                   "--extrusion-width", "0.9"]),
        Case("prusa-cylinder-relative-e", p, ["cylinder"], ["--use-relative-e-distances"]),
        Case("prusa-box-marlin2-limits", p, ["box15"], ["--gcode-flavor", "marlin2", "--machine-limits-usage",
                                                         "emit_to_gcode"]),
        Case("prusa-box-marlin-limits", p, ["box15"], ["--gcode-flavor", "marlin", "--machine-limits-usage",
                                                        "emit_to_gcode"]),
        Case("prusa-box-klipper", p, ["box15"], ["--gcode-flavor", "marlin2", "--start-gcode", KLIPPER_START,
                                                  "--end-gcode", "PRINT_END", "--gcode-label-objects"]),
        Case("prusa-box-reprapfirmware", p, ["box15"], ["--gcode-flavor", "reprapfirmware"]),
        Case("prusa-box-repetier", p, ["box15"], ["--gcode-flavor", "repetier"]),
        Case("prusa-box-smoothie", p, ["box15"], ["--gcode-flavor", "smoothie"]),
        Case("prusa-overhang-arachne", p, ["overhang"], ["--perimeter-generator", "arachne"]),
        Case("prusa-shape-cone", p, ["shape:cone"], [], scale=0.5),
        Case("prusa-shape-torus", p, ["shape:torus"], [], scale=0.3),
        Case("prusa-shape-bunny", p, ["shape:bunny"], [], scale=0.12),
        Case("prusa-shape-hexnut", p, ["shape:M3_hex_nut"], []),
        Case("prusa-box-maxflow", p, ["box15"], [], retime=["--max-flow", "8"]),
        Case("prusa-box-maxspeed", p, ["box15"], [], retime=["--max-speed", "60"]),
        # CuraEngine 4.13 with Cura's Creality Ender-3 definition
        Case("cura-box-grid", c, ["box15"], ["infill_pattern=grid"]),
        Case("cura-box-gyroid-zhop", c, ["box15"], ["infill_pattern=gyroid", "retraction_hop_enabled=true"]),
        Case("cura-cylinder-triangles-ironing", c, ["cylinder"], ["infill_pattern=triangles", "ironing_enabled=true"]),
        Case("cura-star-vase", c, ["star"], ["magic_spiralize=true", "wall_line_count=1", "top_layers=0",
                                              "infill_sparse_density=0"]),
        Case("cura-cone-relative-e", c, ["cone"], ["relative_extrusion=true"]),
        Case("cura-box-firmware-retract", c, ["box15"], ["machine_firmware_retract=true"]),
        Case("cura-box-layer008", c, ["box15"], ["layer_height=0.08", "infill_sparse_thickness=0.08"], scale=0.6),
        Case("cura-box-nozzle08", c, ["box15"], ["machine_nozzle_size=0.8", "line_width=0.8",
                                                  "wall_line_width_0=0.8", "wall_line_width_x=0.8",
                                                  "skin_line_width=0.8", "infill_line_width=0.8",
                                                  "skirt_brim_line_width=0.8", "layer_height=0.4",
                                                  "infill_sparse_thickness=0.4"]),
        Case("cura-overhang-lines", c, ["overhang"], ["infill_pattern=lines"]),
        Case("cura-box-reprap", c, ["box15"], ["machine_gcode_flavor=RepRap (RepRap)"]),
        Case("cura-box-griffin", c, ["box15"], ["machine_gcode_flavor=Griffin"]),
        Case("cura-plate-2-objects", c, ["box15", "cylinder"], [], scale=0.7),
        # Slic3r 1.3
        Case("slic3r-box-defaults", s, ["box15"], []),
        Case("slic3r-cylinder-honeycomb", s, ["cylinder"], ["--fill-pattern", "honeycomb"]),
        Case("slic3r-star-vase", s, ["star"], ["--spiral-vase", "--perimeters", "1", "--top-solid-layers", "0",
                                                "--fill-density", "0"]),
        Case("slic3r-cone-zhop-wipe", s, ["cone"], ["--retract-lift", "0.4", "--wipe"]),
        Case("slic3r-box-firmware-retract-relative", s, ["box15"], ["--use-firmware-retraction",
                                                                     "--use-relative-e-distances"]),
        Case("slic3r-box-layer008", s, ["box15"], ["--layer-height", "0.08", "--first-layer-height", "0.2"],
             scale=0.6),
        Case("slic3r-box-nozzle08", s, ["box15"], ["--nozzle-diameter", "0.8", "--layer-height", "0.4"]),
        Case("slic3r-box-teacup", s, ["box15"], ["--gcode-flavor", "teacup"]),
        Case("slic3r-plate-duplicate", s, ["cylinder"], ["--duplicate", "3"], scale=0.6),
        Case("slic3r-overhang-sequential", s, ["overhang", "box15"], ["--complete-objects"], scale=0.6),
    ]
    # Interleave the slicers, so that a partial run covers all three.
    by_slicer = [[c for c in out if c.slicer == name] for name in (p, c, s)]
    return [case for group in zip_longest(*by_slicer) for case in group if case is not None]


# --- slicing -----------------------------------------------------------------------------------------

def install_slicers() -> dict[str, str]:
    """apt-get update once, then each package on its own (a refused one is reported, not fatal)."""
    status = {}
    subprocess.run(NICE + ["apt-get", "update"], capture_output=True, check=False)
    for pkg in ("prusa-slicer", "cura-engine", "slic3r", "cura"):
        r = subprocess.run(NICE + ["apt-get", "install", "-y", "--no-install-recommends", pkg],
                           capture_output=True, text=True, env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
        status[pkg] = "installed" if r.returncode == 0 else f"refused: {r.stderr.strip().splitlines()[-1:]}"
    return status


def slicer_available(slicer: str) -> bool:
    if slicer == "prusa":
        return shutil.which("prusa-slicer") is not None
    if slicer == "cura":
        return shutil.which("CuraEngine") is not None and (CURA_DEFS / "creality_ender3.def.json").exists()
    return shutil.which("slic3r") is not None


def slicer_version(slicer: str) -> str:
    cmd = {"prusa": ["prusa-slicer", "--help"], "cura": ["CuraEngine", "help"], "slic3r": ["slic3r", "--help"]}[slicer]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    text = (r.stdout + r.stderr).strip().splitlines()
    for line in text:
        if any(w in line for w in ("PrusaSlicer-", "Slic3r 1", "Cura_SteamEngine", "CuraEngine")):
            return line.strip()[:80]
    return text[0][:80] if text else "unknown"


def _model_paths(case: Case, models: dict[str, Path]) -> list[Path]:
    return [SHAPES / f"{m[6:]}.stl" if m.startswith("shape:") else models[m] for m in case.models]


def slice_case(case: Case, models: dict[str, Path], out: Path) -> tuple[bool, str]:
    """Slice one case to ``out``; (ok, message)."""
    paths = _model_paths(case, models)
    if case.slicer == "prusa":
        cmd = ["prusa-slicer", "--export-gcode", "--center", "0,0", f"--bed-shape={BED}", *PRUSA_COMMON,
               "--scale", str(case.scale), *case.options, "-o", str(out), *map(str, paths)]
    elif case.slicer == "slic3r":
        cmd = ["slic3r", "--print-center", "0,0", f"--bed-shape={BED}", "--skirts", "1", "--skirt-distance", "3",
               "--scale", str(case.scale), *case.options, "-o", str(out), *map(str, paths)]
    else:
        cmd = ["CuraEngine", "slice", "-j", str(CURA_DEFS / "creality_ender3.def.json"),
               "-s", "machine_center_is_zero=true", "-s", "center_object=false",
               "-s", f"machine_start_gcode={CURA_START.replace(chr(92) + 'n', chr(10))}",
               "-s", f"machine_end_gcode={CURA_END.replace(chr(92) + 'n', chr(10))}",
               "-s", "adhesion_type=skirt", "-s", "skirt_line_count=1", "-s", "skirt_gap=3",
               "-s", "roofing_layer_count=1", "-s", "layer_height=0.2"]
        for option in case.options:
            cmd += ["-s", option]
        cmd += ["-e0", "-s", "material_diameter=1.75"]
        spacing = 22.0 * case.scale
        for k, path in enumerate(paths):
            x = (k - (len(paths) - 1) / 2) * spacing
            m = case.scale
            # CuraEngine applies the settings given before -l to the mesh it loads
            cmd += ["-e0", "-s", f"mesh_position_x={x:.3f}", "-s", "mesh_position_y=0",
                    "-s", f"mesh_rotation_matrix=[[{m},0,0],[0,{m},0],[0,0,{m}]]", "-l", str(path)]
        cmd += ["-o", str(out)]
    cmd = [c.replace("\\n", "\n") for c in cmd]
    env = {**os.environ, "CURA_ENGINE_SEARCH_PATH": f"{CURA_DEFS}:{CURA_EXTRUDERS}"}
    try:
        r = subprocess.run(NICE + cmd, capture_output=True, text=True, timeout=SLICE_TIMEOUT_S, env=env)
    except subprocess.TimeoutExpired:
        return False, "slicer timed out"
    if r.returncode != 0 or not out.exists() or out.stat().st_size == 0:
        tail = [line for line in (r.stderr + r.stdout).splitlines() if "trace" not in line][-2:]
        return False, f"slicer exit {r.returncode}: {' | '.join(tail)[:300]}"
    return True, ""


# --- re-timing and checking ---------------------------------------------------------------------

def print_centre_mm(path: Path) -> tuple[float, float, float]:
    """Centre (mm) of the bounding box of the extruding moves, and the largest tip radius (mm)."""
    from speedopt.gcode import Move, read_gcode

    xs, ys, r = [], [], 0.0
    for m in read_gcode(path):
        if isinstance(m, Move) and m.kind == "extrude":
            xs += [m.start[0], m.end[0]]
            ys += [m.start[1], m.end[1]]
    if not xs:
        return 0.0, 0.0, 0.0
    cx, cy = (min(xs) + max(xs)) / 2e-3, (min(ys) + max(ys)) / 2e-3
    r = max(math.hypot(x * 1e3 - cx, y * 1e3 - cy) for x, y in zip(xs, ys, strict=True))
    return cx, cy, r


def retime_case(gcode: Path, work: Path, extra: list[str], tolerance_mm: float) -> dict:
    """Run `speedopt retime` in a subprocess and check its outputs."""
    from benchmarks.corpus_checks import check_retimed

    out, report, table = work / f"{gcode.stem}.out.gcode", work / f"{gcode.stem}.report.json", \
        work / f"{gcode.stem}.csv"
    for p in (out, report, table):
        p.unlink(missing_ok=True)
    cx, cy, radius = print_centre_mm(gcode)
    offset = [0.0, 0.0, 0.0]
    if math.hypot(cx, cy) > 1.0:  # the slicer did not centre it: move the G-code origin instead
        offset = [-cx, -cy, 0.0]
    cmd = [sys.executable, "-m", "speedopt", "retime", str(gcode), "-o", str(out), "--jobs", "1",
           "--report", str(report), "--csv", str(table), "--tolerance", str(tolerance_mm),
           "--offset", ",".join(f"{v:.3f}" for v in offset), *extra]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    try:
        r = subprocess.run(NICE + cmd, capture_output=True, text=True, timeout=RETIME_TIMEOUT_S, env=env)
        code, err = r.returncode, r.stderr
    except subprocess.TimeoutExpired:
        code, err = -1, "timed out"
    wall = time.perf_counter() - t0
    row = {"exit": code, "wall_s": round(wall, 2), "offset_mm": offset, "print_radius_mm": round(radius, 2),
           "retime_options": extra}
    if code != 0:
        lines = [line for line in err.strip().splitlines() if line.strip()]
        row["error"] = (lines[-1] if lines else "")[:400]
        row["traceback"] = "Traceback" in err
        row["checks"] = "not run"
        return row
    data = json.loads(report.read_text())
    row.update(moves=data["moves"], duration_s=data["duration_s"], slicer_estimate_s=data.get("slicer_estimate_s"),
               fallbacks=data.get("fallbacks", 0), chains=data.get("chains", 0), windows=data.get("windows", 0),
               warnings=len(data.get("warnings", [])), moves_per_s=round(data["moves"] / wall, 1))
    res = check_retimed(gcode, out, data, table, tolerance_mm, offset_mm=offset)
    row["checks"] = "pass" if res.ok else "fail"
    row["failures"] = res.failures
    row["figures"] = {k: v for k, v in res.figures.items() if not isinstance(v, list)}
    return row


def symptom(row: dict) -> str:
    if row.get("slice_error"):
        return "slice failed"
    if row.get("exit") != 0:
        err = row.get("error", "")
        return f"exit {row.get('exit')}: {err[:90]}"
    if row.get("checks") != "pass":
        return "; ".join(f"{k}: {v[:80]}" for k, v in row.get("failures", {}).items())
    return ""


def markdown(rows: list[dict], meta: dict) -> str:
    lines = ["# Multi-slicer corpus", "",
             "Generated by `python -m benchmarks.corpus` (issue 17). Each file is sliced, re-timed with "
             "`speedopt retime --jobs 1 --report --csv` and checked by `benchmarks/corpus_checks.py` (extrusion "
             "totals, pass-through, geometry within the tolerance, drive limits by the inverse dynamics on the CSV "
             "trajectory, report consistency).", "",
             f"Machine: {meta['machine'].get('cpu')} ({meta['machine'].get('cores')} cores, shared), "
             f"speedopt at {meta.get('commit')}. Slicers: "
             + ", ".join(f"{k}: {v}" for k, v in meta["slicers"].items()),
             "",
             "| file | slicer | moves | exit | checks | fallbacks | moves/s | symptom |",
             "|---|---|---:|---:|---|---:|---:|---|"]
    for row in rows:
        lines.append(f"| {row['name']} | {row['slicer']} | {row.get('moves', '')} | {row.get('exit', '')} | "
                     f"{row.get('checks', '')} | {row.get('fallbacks', '')} | {row.get('moves_per_s', '')} | "
                     f"{symptom(row).replace('|', '/')} |")
    ok = sum(1 for r in rows if r.get("checks") == "pass")
    lines += ["", f"{ok} of {len(rows)} files re-time with exit 0 and pass every check; "
                  f"{sum(r.get('moves', 0) for r in rows)} moves in all."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.corpus", description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", help="case names (or prefixes) to run")
    parser.add_argument("--limit", type=int, help="run at most this many cases")
    parser.add_argument("--install", action="store_true", help="apt-get install the slicers first")
    parser.add_argument("--work", default="/tmp/speedopt-corpus", help="folder for models, G-code and outputs")
    parser.add_argument("--tolerance", type=float, default=0.02, help="--tolerance for speedopt retime (mm)")
    parser.add_argument("--json", default=str(HERE / "corpus.json"), help="results JSON")
    parser.add_argument("--markdown", default=str(HERE / "CORPUS.md"), help="results table (Markdown)")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    args = parser.parse_args(argv)

    from benchmarks.common import machine_description

    selected = cases()
    if args.list:
        for case in selected:
            print(case.name)
        return 0
    if args.only:
        selected = [c for c in selected if any(c.name.startswith(o) for o in args.only)]
    if args.limit:
        selected = selected[:args.limit]
    meta: dict = {"machine": machine_description()}
    if args.install:
        meta["install"] = install_slicers()
    meta["slicers"] = {s: (slicer_version(s) if slicer_available(s) else "not installed")
                       for s in ("prusa", "cura", "slic3r")}
    try:
        meta["commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                        text=True).stdout.strip()
    except OSError:
        meta["commit"] = "unknown"
    work = Path(args.work)
    models = make_models(work / "models")
    rows = []
    print(f"{'file':40s} {'slicer':7s} {'moves':>7s} {'exit':>4s} {'checks':8s} {'fallb':>5s} {'moves/s':>8s}")
    for case in selected:
        row: dict = {"name": case.name, "slicer": case.slicer, "models": case.models, "slicer_options": case.options,
                     "scale": case.scale}
        if not slicer_available(case.slicer):
            row["slice_error"] = "slicer not installed"
            rows.append(row)
            continue
        gcode = work / "gcode" / f"{case.name}.gcode"
        gcode.parent.mkdir(parents=True, exist_ok=True)
        ok, message = slice_case(case, models, gcode)
        if not ok:
            row["slice_error"] = message
        else:
            row["gcode_bytes"] = gcode.stat().st_size
            (work / "out").mkdir(parents=True, exist_ok=True)
            row.update(retime_case(gcode, work / "out", case.retime, args.tolerance))
        rows.append(row)
        print(f"{case.name:40s} {case.slicer:7s} {row.get('moves', ''):>7} {row.get('exit', ''):>4} "
              f"{row.get('checks', ''):8s} {row.get('fallbacks', ''):>5} {row.get('moves_per_s', ''):>8}  "
              f"{symptom(row)[:100]}", flush=True)
        # written after every file, so that an interrupted run keeps what it has
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
        Path(args.markdown).write_text(markdown(rows, meta))
    passed = sum(1 for r in rows if r.get("checks") == "pass")
    print(f"{passed}/{len(rows)} pass; wrote {args.json} and {args.markdown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
