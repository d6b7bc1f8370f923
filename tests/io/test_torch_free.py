"""io/ reads and writes files without torch: the detection workers and small tools import it cheaply."""

import subprocess
import sys


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys; print('\\n'.join(sys.modules))"],
                         capture_output=True, text=True, check=True).stdout
    return set(out.split())


def test_io_does_not_import_torch():
    mods = _modules_after("import tensorhand.io, tensorhand.io.outputs, tensorhand.io.overrides, tensorhand.io._files")
    assert "tensorhand.io.rig" in mods and "tensorhand.io.overrides" in mods  # the check saw the modules load
    assert "torch" not in mods, sorted(m for m in mods if m.startswith("torch"))[:5]
