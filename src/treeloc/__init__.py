"""treeloc: tree recognition and GPS-free localisation in orchards from 2D LiDAR.

Implements "LiDAR Based Tree and Platform Localisation in Almond Orchards":
row passes -> 0.2 m slices -> HSMM segmentation -> height signatures -> HMM matching.
"""

__version__ = "0.1.0"
