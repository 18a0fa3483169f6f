"""Demo datasets on TorchRL replay buffers: on-disk format, splits, samplers, HDF5 import/export."""
__all__ = []
