"""Entry points (`nerfstudio.dataparser_configs`) of the sparse-view dataparsers: llff-data, blender-sparse,
nerfstudio-sparse.

nerfstudio loads this module while its base_datamanager is only half imported, so it may import dataparser
modules only: never nerfstudio.plugins.types, the trainer or the pipelines.
"""

from nerfstudio.plugins.registry_dataparser import DataParserSpecification

from dualdiff3d_ns.data.blender_sparse_dataparser import BlenderSparseDataParserConfig
from dualdiff3d_ns.data.llff_dataparser import LLFFDataParserConfig
from dualdiff3d_ns.data.nerfstudio_sparse_dataparser import NerfstudioSparseDataParserConfig

llff_data = DataParserSpecification(
    config=LLFFDataParserConfig(),
    description="LLFF forward-facing scene (poses_bounds.npy + images_N/) with the sparse-view split",
)

blender_sparse = DataParserSpecification(
    config=BlenderSparseDataParserConfig(),
    description="Blender / NeRF-synthetic scene (transforms_{train,val,test}.json pooled) with the sparse-view split",
)

nerfstudio_sparse = DataParserSpecification(
    config=NerfstudioSparseDataParserConfig(),
    description="nerfstudio-data / COLMAP transforms.json scene with the sparse-view split",
)
