"""The authors' setting of ``mmc-gcs paper`` flown on the two-process SITL (issue 13), against the
independent re-implementation of the authors' closed loop (bench/authors_model.py).

One module fixture flies the setting under the nominal plant and Table 1's conditions with both
controllers (ten SITL runs, two at a time). Before issue 13 the paper's controller "diverged"
under cond1/2/4 (it sagged into the ground of the realistic setting); here it must stay bounded,
sag by its thrust deficit over its altitude gain, and agree with the re-implementation.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import sys
from pathlib import Path

import pytest

from gcs.paper import PaperConfig, run_paper
from gcs.report import validate_summary

pytestmark = [pytest.mark.process, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
#: Conditions whose re-implementation result the SITL must match within 10 %.
AGREEING = ("nominal", "cond1", "cond2", "cond4")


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


@pytest.mark.xfail(strict=True, reason="cond3: the SITL's baseline diverges from the 5 deg hover roll where the "
                                       "re-implementation stays bounded (docs/control.md, open)")
def test_cond3_baseline_stays_bounded(authors_runs):
    _, _, runs = authors_runs
    run = runs[("cond3", "paper")]
    assert run["failure"] == "" and run["rmse_m"] < 1.0 and not math.isnan(run["rmse_m"])
