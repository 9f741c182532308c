"""3D Gaussian-splatting map on the CPU: model, differentiable tile rasterizer (+ pure-torch reference oracle),
losses, incremental mapper and export (3DGS PLY, PointCloud2 array layout)."""
from genie4d_core.slam.gaussians.export import (
    POINTCLOUD_DTYPE,
    read_ply,
    to_pointcloud_array,
    write_ply,
)
from genie4d_core.slam.gaussians.losses import LossConfig, depth_to_normals, mapping_loss, psnr, ssim
from genie4d_core.slam.gaussians.mapper import GaussianMapper, MapperConfig, MapperError
from genie4d_core.slam.gaussians.model import GaussianModel
from genie4d_core.slam.gaussians.rasterizer import RasterConfig, RenderOutput, render

__all__ = [
    "POINTCLOUD_DTYPE",
    "GaussianMapper",
    "GaussianModel",
    "LossConfig",
    "MapperConfig",
    "MapperError",
    "RasterConfig",
    "RenderOutput",
    "depth_to_normals",
    "mapping_loss",
    "psnr",
    "read_ply",
    "render",
    "ssim",
    "to_pointcloud_array",
    "write_ply",
]
