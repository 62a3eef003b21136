"""The committed records of long runs (scripts/_records.py): a record reads back as the run it was
written from, and docs/large-domain.md drawn from records alone, the run directories gone, is the
page drawn from the runs."""
from __future__ import annotations

import os
import shutil
import sys

import numpy as np
import pytest

from conftest import run_cli

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REF = os.path.join(ROOT, "runs", "reference.toml")
sys.path.insert(0, os.path.join(ROOT, "scripts"))

import _records  # noqa: E402
import large_domain  # noqa: E402


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Two small finished runs laid out as scripts/large_domain.py leaves them (work/nN, work/nN.log)."""
    work = tmp_path_factory.mktemp("large")
    for n in (12, 20):
        out = work / f"n{n}"
        log = run_cli(["run", REF, "--output", str(out), "--set", f"lattice.n={n}", "--set", "run.step_rule=batched",
                       "--set", "output.progress_seconds=0"], np_=1)
        (work / f"n{n}.log").write_text(log.stdout + log.stderr)
    return work


def test_record_reads_back_as_the_run(work, tmp_path):
    run = _records.run_with_sizes(str(work / "n20"), parts=[("step 0", "percolated")])
    _records.write_record(run, str(tmp_path / "rec"), source="test")
    back = _records.read_record(str(tmp_path / "rec"))
    assert sorted(back["series"]) == sorted(run["series"])
    for name, column in run["series"].items():
        assert back["series"][name].dtype.kind == ("i" if column.dtype.kind in "iub" else "f"), name
        np.testing.assert_allclose(back["series"][name], column, rtol=1e-11, atol=0, err_msg=name)
    for group in _records.GROUPS:
        kept = sorted(set(_records.FIELDS) & set(run[group]))      # the initial group: its apertures
        assert sorted(back[group]) == kept and "aperture_x" in kept
        for name in kept:
            np.testing.assert_allclose(back[group][name], run[group][name], rtol=6e-8,
                                       atol=1e-30, err_msg=f"{group}/{name}")
    assert back["config"] == run["config"] and back["attrs"]["percolated"]
    assert (back["bytes"], back["run_h5"], back["parts"]) == (run["bytes"], run["run_h5"], [("step 0", "percolated")])
    # Compact: the fields at single precision, compressed, below the run file they came from.
    assert os.path.getsize(tmp_path / "rec" / "fields.npz") < 0.5 * run["run_h5"]


def test_document_from_records_alone_is_the_document_from_the_runs(work, tmp_path):
    records, docs = tmp_path / "records", tmp_path / "docs"
    docs.mkdir()
    large_domain.document(str(work), [12, 20], 1, str(docs / "from_runs.md"), str(records))
    assert sorted(os.listdir(records)) == ["large_n12", "large_n20"]
    gone = tmp_path / "no_runs"                     # the run directories are gone: only the records
    gone.mkdir()
    large_domain.document(str(gone), [12, 20], 1, str(docs / "from_records.md"), str(records))
    assert (docs / "from_records.md").read_text() == (docs / "from_runs.md").read_text()
    assert {"large_n20_saturation.png", "large_n20_deformation.png", "large_vs_n.png"} <= set(os.listdir(docs / "figures"))
    shutil.rmtree(records / "large_n12")
    large_domain.document(str(gone), [12, 20], 1, str(docs / "one.md"), str(records))
    assert "| 12 |" not in (docs / "one.md").read_text() and "| 20 |" in (docs / "one.md").read_text()
