"""Cura post-processing script: re-time the sliced G-code with speedopt.

Install: copy this file into the ``scripts`` folder of Cura's configuration folder (Help > Show
Configuration Folder), restart Cura, then Extensions > Post Processing > Modify G-Code > Add a
script > "speedopt re-timing".  Cura loads a script file by its name and expects a class of the
same name, hence ``class cura_speedopt``.

Cura hands ``execute`` one string per chunk (the header, the start G-code, then one chunk per
layer, then the end G-code).  The chunks are joined with a marker comment between them (comments
do not interrupt speedopt's print chains), re-timed in one piece, and split back at the markers,
so Cura gets exactly as many chunks as it gave.  speedopt runs in-process when Cura's Python can
import it (set "speedopt site-packages" to a matching environment's ``site-packages``), otherwise
through the ``speedopt`` command (set "speedopt command"), on a temporary file.

Written against Cura's documented Script API (``getSettingDataString``, ``execute``,
``getSettingValueByKey``); not run inside Cura.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

try:
    from ..Script import Script  # inside Cura's PostProcessingPlugin
except ImportError:  # outside Cura (tests, command line): a stand-in with the same interface
    class Script:  # type: ignore[no-redef]
        def __init__(self) -> None:
            self._values: dict[str, object] = {}

        def getSettingValueByKey(self, key: str):  # noqa: N802 - Cura's API name
            defaults = json.loads(self.getSettingDataString())["settings"]
            return self._values.get(key, defaults[key]["default_value"])

MARK = ";speedopt: Cura chunk boundary"


class cura_speedopt(Script):  # noqa: N801 - Cura requires the class to be named like the file
    def getSettingDataString(self) -> str:  # noqa: N802 - Cura's API name
        return json.dumps({
            "name": "speedopt re-timing",
            "key": "cura_speedopt",
            "metadata": {},
            "version": 2,
            "settings": {
                "tolerance": {
                    "label": "Corner blend tolerance", "unit": "mm", "type": "float", "default_value": 0.02,
                    "minimum_value": "0.0001", "maximum_value_warning": "0.2",
                    "description": "How far the nozzle may cut a corner (mm).",
                },
                "machine_file": {
                    "label": "Machine file", "type": "str", "default_value": "",
                    "description": "speedopt machine description (TOML); empty: the built-in reference machine.",
                },
                "site_packages": {
                    "label": "speedopt site-packages", "type": "str", "default_value": "",
                    "description": "site-packages of a Python environment with speedopt for Cura's Python version "
                                   "(tried first, in-process).",
                },
                "command": {
                    "label": "speedopt command", "type": "str", "default_value": "speedopt",
                    "description": "The speedopt executable, used when speedopt cannot be imported.",
                },
            },
        })

    def execute(self, data: list[str]) -> list[str]:
        lines: list[str] = []
        for k, chunk in enumerate(data):
            if k:
                lines.append(MARK)
            lines.extend(chunk.split("\n"))
        tolerance = float(self.getSettingValueByKey("tolerance"))
        machine_file = str(self.getSettingValueByKey("machine_file") or "")
        try:
            out = self._retime(lines, tolerance, machine_file)
        except Exception as exc:  # keep Cura's G-code usable; say why it was not re-timed
            _log(f"speedopt: G-code not re-timed: {exc}")
            return data
        chunks: list[list[str]] = [[]]
        for line in out:
            if line == MARK:
                chunks.append([])
            else:
                chunks[-1].append(line)
        if len(chunks) != len(data):  # cannot happen (markers are kept verbatim); be safe
            _log("speedopt: chunk structure changed; G-code not re-timed")
            return data
        # Each chunk ends as Cura's did (the Klipper settings restored at the end follow its last newline).
        return [text if text.endswith("\n") or not before.endswith("\n") else text + "\n"
                for text, before in zip(("\n".join(c) for c in chunks), data, strict=True)]

    def _retime(self, lines: list[str], tolerance_mm: float, machine_file: str) -> list[str]:
        extra = str(self.getSettingValueByKey("site_packages") or "")
        if extra and extra not in sys.path:
            sys.path.append(extra)
        try:
            from speedopt import load_machine
            from speedopt.retime import retime_gcode
        except ImportError:
            return self._retime_by_command(lines, tolerance_mm, machine_file)
        machine = load_machine(machine_file or None)
        out, _ = retime_gcode(lines, machine, tolerance_mm * 1e-3, file="Cura G-code", progress=False)
        return list(out)

    def _retime_by_command(self, lines: list[str], tolerance_mm: float, machine_file: str) -> list[str]:
        fd, path = tempfile.mkstemp(suffix=".gcode", prefix="speedopt-cura-")
        try:
            with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
                f.write("\n".join(lines) + "\n")
            cmd = [str(self.getSettingValueByKey("command") or "speedopt"), "retime", path,
                   "--tolerance", repr(tolerance_mm)]
            if machine_file:
                cmd += ["--machine", machine_file]
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(res.stderr.strip() or f"{cmd[0]} exited with {res.returncode}")
            with open(path, encoding="utf-8") as f:
                text = f.read()
            return text[:-1].split("\n") if text.endswith("\n") else text.split("\n")
        finally:
            os.unlink(path)


def _log(message: str) -> None:
    try:
        from UM.Logger import Logger  # Cura's logger

        Logger.log("w", message)
    except ImportError:
        print(message, file=sys.stderr)
