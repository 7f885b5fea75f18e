"""Episode datasets: crash-safe HDF5 shards, read back, exported.

>>> from keto.data import open_dataset
>>> ds = open_dataset("out/hammer-oracle")        # doctest: +SKIP
>>> len(ds), ds.seeds[:3], ds[0]["points"].shape  # doctest: +SKIP
>>> batch = ds.arrays()                          # doctest: +SKIP  (every field, stacked, by seed)

See :mod:`keto.data.store` for the layout and its crash-safety argument and
:mod:`keto.data.schema` for the columns (a task's measurements among them).

Collecting runs policies, and policies and models read datasets, so the collector
(:mod:`keto.data.collect`) is not part of this package's interface: import it from its module.
"""

from keto.data.export import EXPORT_FORMATS, export_lerobot, export_npz
from keto.data.schema import FIELDS, FILL, NUMERIC_FIELDS, STRING_FIELDS, Schema
from keto.data.store import Dataset, format_info, open_dataset, tool_family

__all__ = ["EXPORT_FORMATS", "FIELDS", "FILL", "NUMERIC_FIELDS", "STRING_FIELDS", "Dataset", "Schema",
           "export_lerobot", "export_npz", "format_info", "open_dataset", "tool_family"]
