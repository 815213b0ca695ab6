"""The quickstart notebook executes headless from a clean kernel, so it cannot rot."""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "experiments" / "notebooks" / "quickstart.ipynb"


@pytest.mark.slow
def test_quickstart_runs_and_shows_its_outputs(tmp_path, monkeypatch):
    nb = nbformat.read(NOTEBOOK, as_version=4)
    # The kernel compiles as the suite's processes do (fast_compile: the same random bits, the dCAP init of
    # the untrained branch in 4 s instead of 12 s), from an IPython startup file that leaves no name
    # behind in the notebook's namespace.
    startup = tmp_path / "ipython" / "profile_default" / "startup"
    startup.mkdir(parents=True)
    fast = Path(__file__).with_name("fast_compile.py")
    call = f"__import__('runpy').run_path({str(fast)!r})['unroll_cpu_threefry']()"
    (startup / "00-fast-compile.py").write_text(call + "\n")
    monkeypatch.setenv("IPYTHONDIR", str(tmp_path / "ipython"))
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                            resources={"metadata": {"path": str(ROOT)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 2, "the six views and the articulation plot must render"
    tables = [o["data"]["text/markdown"] for o in outputs if "text/markdown" in o.get("data", {})]
    assert any("Static Calibration" in t for t in tables), "the sweep table is missing"
    assert any("dCAP" in t and "ΔT" in t for t in tables), "the calibrator's error table is missing"
