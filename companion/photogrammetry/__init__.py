"""The photogrammetric system (PS): landmarks in a frame -> camera pose -> body pose fix.

* :mod:`~companion.photogrammetry.camera` - pinhole camera with OpenCV distortion; the mount;
* :mod:`~companion.photogrammetry.landmarks` - the landmark map, detection and identification;
* :mod:`~companion.photogrammetry.pose` - P3P, solution choice, covariance, the fix record.

Part of the pure core: numpy and OpenCV only, no files, clocks or logging configuration
(:mod:`companion.config` reads the files). Submodules are imported explicitly, so importing
the package costs nothing.
"""
