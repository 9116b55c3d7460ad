"""ecsv-recon: metric, temporally consistent stereo video depth, poses and meshes.

Implements "Edge-aware Consistent Stereo Video Depth Estimation" (ECSV). The conventions
used everywhere (pose direction, pixel centres, depth vs disparity, units, image layout)
are written once in :mod:`ecsv_recon.geometry`.
"""

__version__ = "0.1.0"

#: Version of the run-directory layout. Bumped when a run directory written by an older
#: version can no longer be read; the pipeline refuses such directories.
RUN_FORMAT_VERSION = 1
