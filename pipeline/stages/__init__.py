"""The stage machinery: the cached, atomic store of Parquet parts, the folder's manifest, and the
two stage runners (``preprocess``: raw -> parsed -> tracks -> features -> samples; ``make_missing``:
a derived missing-frame set)."""
