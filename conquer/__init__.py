"""conquer: ConQueR / Voxel-DETR 3D object detection on the Waymo Open Dataset."""

__version__ = "0.1.0"
