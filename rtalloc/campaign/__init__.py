"""Campaigns: many flights of several methods under wind, model error and sensor noise, on Dask.

:mod:`.spec` reads and checks the TOML spec and samples the paired cases; :mod:`.flight` flies
one case with one method into one row; :mod:`.runner` runs the flights on a Dask cluster
(embedded or remote), resumable; :mod:`.results` reads and writes the Parquet rows and writes
``flights.parquet``, ``summary.json`` (with paired comparisons) and the figures.
"""

from rtalloc.campaign.spec import CampaignSpec, SpecError, load_spec, parse_spec

__all__ = ["CampaignSpec", "SpecError", "load_spec", "parse_spec"]
