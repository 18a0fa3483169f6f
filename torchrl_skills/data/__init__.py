"""Demo datasets on TorchRL replay buffers: on-disk format, splits, samplers, HDF5 import/export."""
from torchrl_skills.data.dataset import DemoDataset, DemoStorage, EpisodeLoader, EpisodeSliceSampler
from torchrl_skills.data.hdf5 import SIM_STATE, export_robomimic, import_libero, import_robomimic, sorted_demo_names
from torchrl_skills.data.memory import reuse_freed_memory
from torchrl_skills.data.transforms import AttachLanguage, ImageToFloat, image_transform
from torchrl_skills.data.writer import DemoWriter, read_metadata

__all__ = [
    "DemoWriter", "read_metadata",
    "DemoDataset", "DemoStorage", "EpisodeLoader", "EpisodeSliceSampler",
    "ImageToFloat", "image_transform", "AttachLanguage",
    "import_robomimic", "import_libero", "export_robomimic", "sorted_demo_names", "SIM_STATE",
    "reuse_freed_memory",
]
