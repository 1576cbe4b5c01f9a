"""Baselines behind the refiner's interface (:class:`catre.refiner.FrameRefiner`): Open3D ICP and
"no refinement". ``catre refine --method icp|none`` runs them on exactly CATRE's inputs."""

from .icp import ICP_DIRECTIONS, ICP_METHODS, IcpRefiner, IcpResult, NoRefiner, icp_refine, require_open3d

__all__ = [
    "ICP_DIRECTIONS",
    "ICP_METHODS",
    "IcpRefiner",
    "IcpResult",
    "NoRefiner",
    "icp_refine",
    "require_open3d",
]
