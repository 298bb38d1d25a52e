"""Campaigns: many closed-loop runs of one scenario (Monte-Carlo draws crossed with a grid,
crossed with controllers), on a local process pool or a Dask cluster.

``spec`` reads campaign files (``load_campaign``), ``runs`` plans the runs (``plan``) and
runs one (``execute``), ``executors`` holds the ``Executor`` protocol and the local
executors, ``results`` the folder and ``results.parquet`` (pyarrow: the ``campaign``
extra), ``command`` the ``flatvpc campaign`` command (``run_campaign``).
"""

from flatvpc.report.campaign.executors import Executor, PoolExecutor, SerialExecutor
from flatvpc.report.campaign.runs import RunSpec, execute, failed_row, plan
from flatvpc.report.campaign.spec import (
    UNSET,
    Campaign,
    CampaignError,
    CampaignSpec,
    load_campaign,
    shipped_campaigns,
)

__all__ = ["UNSET", "Campaign", "CampaignError", "CampaignSpec", "Executor", "PoolExecutor",
           "RunSpec", "SerialExecutor", "execute", "failed_row", "load_campaign", "plan",
           "shipped_campaigns"]
