"""The authors' setting of ``mmc-gcs paper`` flown on the two-process SITL (issue 13), against the
independent re-implementation of the authors' closed loop (bench/authors_model.py).

One module fixture flies the setting under the nominal plant and Table 1's conditions with both
controllers (ten SITL runs, two at a time). Before issue 13 the paper's controller "diverged"
under cond1/2/4 (it sagged into the ground of the realistic setting); here it must stay bounded,
sag by its thrust deficit over its altitude gain, and agree with the re-implementation, under
cond3 too (it flipped while the accelerometer was a point sample: tests/test_paper_cond3.py).
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest

from gcs.paper import PaperConfig, run_paper
from gcs.report import validate_summary

pytestmark = [pytest.mark.process, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
#: Conditions whose re-implementation result the SITL must match within 10 %: all of them.
AGREEING = ("nominal", "cond1", "cond2", "cond3", "cond4")


def _authors_model():
    spec = importlib.util.spec_from_file_location("authors_model", REPO / "bench" / "authors_model.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["authors_model"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def authors_runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("authors")
    result = run_paper(out, PaperConfig(settings=("authors",), jobs=min(2, os.cpu_count() or 1)), progress=False)
    summary = json.loads((out / "summary.json").read_text())
    validate_summary(summary)
    return out, result, {(r["condition"], r["controller"]): r for r in summary["runs"]}


@pytest.fixture(scope="module")
def reimplementation():
    model = _authors_model()
    return {c: model.rms_error(model.simulate(c)) for c in AGREEING}


def test_cond1_baseline_stays_bounded_and_shows_its_sag(authors_runs, reimplementation):
    _, result, runs = authors_runs
    run = runs[("cond1", "paper")]
    assert run["setting"] == "authors" and run["status"] == "ok" and run["failure"] == ""
    assert not run["flipped"] and run["ground_contact_s"] == 0.0 and run["gear_min_height_m"] > 8.0
    # No altitude integral: the body's extra 0.18 kg sags the vehicle by 0.18 g / 2.58 = 0.68 m.
    assert run["sag_m"] == pytest.approx(0.18 * 9.81 / 2.58199, rel=0.05)
    assert run["rmse_m"] < 1.0 and run["metrics"]["window_s"] > 15.0
    # At rest at the origin at t = 0 (truth velocity is sent in cm/s).
    assert run["start_speed_m_s"] <= 0.03 and run["start_offset_m"] <= 0.05


@pytest.mark.parametrize("condition", AGREEING)
def test_baseline_agrees_with_the_reimplementation(authors_runs, reimplementation, condition):
    _, _, runs = authors_runs
    run, model = runs[(condition, "paper")], reimplementation[condition]
    print(f"\nauthors {condition}/paper: SITL RMS {run['rmse_m']:.4f} m, re-implementation {model['rmse_m']:.4f} m; "
          f"sag {run['sag_m']:.3f} / {model['sag_m']:.3f} m")
    assert run["failure"] == "" and not run["flipped"]
    assert run["rmse_m"] == pytest.approx(model["rmse_m"], rel=0.10)
    assert run["sag_m"] == pytest.approx(model["sag_m"], abs=0.05)


@pytest.mark.parametrize("condition", ["nominal", "cond1", "cond2", "cond3", "cond4"])
def test_lqr_within_two_centimetres_and_ten_times_better(authors_runs, condition):
    _, result, runs = authors_runs
    lqr, paper = runs[(condition, "lqr")], runs[(condition, "paper")]
    assert lqr["failure"] == "" and lqr["events"]["mass_peak_m"] < 0.19  # the abrupt start stays within the travel
    assert lqr["rmse_m"] <= 0.02
    assert paper["rmse_m"] >= 10.0 * lqr["rmse_m"]


def test_cond3_baseline_stays_bounded_from_the_rolled_hover(authors_runs, reimplementation):
    """cond3's hover is rolled by the tilt; the paper's controller starts there with its masses on the stop."""
    _, _, runs = authors_runs
    run = runs[("cond3", "paper")]
    assert run["failure"] == "" and not run["flipped"] and run["status"] == "ok"
    assert run["rmse_m"] == pytest.approx(reimplementation["cond3"]["rmse_m"], rel=0.10)
    # The re-implementation gives the same RMS from the level start (the paper's X(0) = 0) and from the hover.
    model = _authors_model()
    hover = model.rms_error(model.simulate("cond3", hover_start=True))
    assert hover["rmse_m"] == pytest.approx(reimplementation["cond3"]["rmse_m"], rel=0.01)
