"""stereo_dic: online stereo digital image correlation for ROS 2.

``stereo_dic.core`` and ``stereo_dic.synthetic`` are ROS-free (numpy, OpenCV, numba);
``stereo_dic.ros`` converts messages and bags; ``stereo_dic.nodes`` are the rclpy nodes;
``stereo_dic.cli`` is the ``stereo-dic`` command.
"""
__version__ = "0.1.0"
