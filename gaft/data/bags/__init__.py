"""From robot logs to gaft's datasets: ROS 1 and ROS 2 bags read through ``rosbags``.

- :mod:`~gaft.data.bags.reader`: opening bags (``AnyReader`` and its typestores), topic checks, walks;
- :mod:`~gaft.data.bags.images`: Image / CompressedImage / compressedDepth messages → NumPy images;
- :mod:`~gaft.data.bags.camera_info`: CameraInfo → the camera, distortion, undistortion maps;
- :mod:`~gaft.data.bags.sync`: exact timestamps, nearest-timestamp pairing, subsampling (pure);
- :mod:`~gaft.data.bags.scan`: the checked scan of a bag and the walk over its selected images;
- :mod:`~gaft.data.bags.writer`: decoding and writing frames in worker processes, atomically;
- :mod:`~gaft.data.bags.import_bag`: bags → the Stage 1 RGB-D layout (``gaft data import-bag``);
- :mod:`~gaft.data.bags.events`: events.csv, hazard windows, normal sampling, candidate events;
- :mod:`~gaft.data.bags.hazard_set`: bags + verified events → the Stage 2 hazard set (``gaft data hazard-set``).

``rosbags`` is the optional extra ``ros``; these modules import it only when a bag is opened.
"""

from gaft.data.bags.errors import BagError

__all__ = ["BagError"]
