"""The former home of the whole-file writers, kept so that old imports work: they are in
:mod:`granular.atomic_write`, below every package that writes files."""

from granular.atomic_write import megabytes, replace_with, write_hdf5

__all__ = ["megabytes", "replace_with", "write_hdf5"]
