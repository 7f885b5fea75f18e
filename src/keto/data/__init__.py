"""Episode datasets: collect episodes into crash-safe HDF5 shards, read them back, export them.

>>> from keto.data import open_dataset
>>> ds = open_dataset("out/hammer-oracle")        # doctest: +SKIP
>>> len(ds), ds.seeds[:3], ds[0]["points"].shape  # doctest: +SKIP
>>> batch = ds.arrays()                          # doctest: +SKIP  (every field, stacked, by seed)

See :mod:`keto.data.store` for the layout and its crash-safety argument, and
:mod:`keto.data.collect` for collection and resuming.
"""

from keto.data.store import FIELDS, NUMERIC_FIELDS, STRING_FIELDS, Dataset, format_info, open_dataset, tool_family

__all__ = ["FIELDS", "NUMERIC_FIELDS", "STRING_FIELDS", "CollectConfig", "Dataset", "collect_dataset",
           "export_lerobot", "export_npz", "format_info", "open_dataset", "tool_family"]


def __getattr__(name):  # the collector and exporters load on first use
    # (the module keto.data.collect holds collect(); the package calls it collect_dataset)
    if name in ("CollectConfig", "collect_dataset"):
        from keto.data.collect import CollectConfig, collect

        return CollectConfig if name == "CollectConfig" else collect
    if name in ("export_lerobot", "export_npz"):
        from keto.data import export as _export

        return getattr(_export, name)
    raise AttributeError(f"module 'keto.data' has no attribute {name!r}")
