"""Instrumented dataset wrapper for tests that check how much of a file a read touches."""

import numpy as np


class CountingDataset:
    """Wraps an h5py dataset; every ``ds[key]`` appends the number of values read to ``log``."""

    def __init__(self, ds, log: list):
        self.ds, self.log = ds, log

    def __getitem__(self, key):
        out = self.ds[key]
        self.log.append(np.size(out))
        return out

    def __getattr__(self, name):
        return getattr(self.ds, name)
