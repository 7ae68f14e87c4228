"""Thin rclpy nodes on top of stereo_dic.core, one per job."""
