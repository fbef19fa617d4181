"""Datasets: the HDF5 demonstration format, training windows and the normaliser."""

from stamp_ms.data.hdf5_format import (
    FORMAT_VERSION,
    DatasetInfo,
    Episode,
    demo_keys,
    open_dataset,
    read_episode,
    read_info,
    write_dataset,
    write_episode,
)
from stamp_ms.data.normalizer import MinMaxNormalizer
from stamp_ms.data.window_dataset import WindowConfig, WindowDataset

__all__ = [
    "FORMAT_VERSION",
    "DatasetInfo",
    "Episode",
    "MinMaxNormalizer",
    "WindowConfig",
    "WindowDataset",
    "demo_keys",
    "open_dataset",
    "read_episode",
    "read_info",
    "write_dataset",
    "write_episode",
]
