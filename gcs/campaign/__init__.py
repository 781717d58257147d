"""Monte Carlo campaigns of seeded SITL flights on dask.distributed (``mmc-gcs campaign``, docs/campaigns.md).

From Python, as from the command line::

    from distributed import Client
    from gcs.campaign import default_spec, load_spec, run_campaign

    spec = default_spec().with_runs(50)          # or load_spec("my.toml")
    with Client(n_workers=2, threads_per_worker=1) as client:
        table = run_campaign(spec, client, out_dir="results/campaign")   # a pandas DataFrame
    print(table.attrs["summary"]["success"])

:func:`fly_runs` flies any list of scenarios or :class:`Run` s (the envelope and fault
studies build their own). The modules: :mod:`.spec` (the TOML spec), :mod:`.sampling`
(dispersions, runs), :mod:`.worker` (what runs in a Dask worker), :mod:`.analysis` (a run's
row from its record), :mod:`.engine` (clusters, batches, retries), :mod:`.store` (the folder,
the journal, resume), :mod:`.table`, :mod:`.summary`, :mod:`.report`, :mod:`.replay`,
:mod:`.cli`. Names are imported on first use, so ``import gcs.campaign`` loads nothing heavy.
"""

from __future__ import annotations

import importlib

__all__ = ["CampaignError", "CampaignSpec", "Run", "SpecChanged", "SpecError", "analyse", "cluster", "default_spec",
           "fly_runs", "load_spec", "parse_spec", "replay", "run_campaign", "sample_runs", "summarise"]

_WHERE = {
    "CampaignError": "engine", "cluster": "engine", "fly_runs": "engine", "run_campaign": "engine",
    "CampaignSpec": "spec", "SpecError": "spec", "default_spec": "spec", "load_spec": "spec", "parse_spec": "spec",
    "Run": "sampling", "sample_runs": "sampling", "SpecChanged": "store", "analyse": "analysis",
    "summarise": "summary", "replay": "replay",
}


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'gcs.campaign' has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
