"""Where frames come from: the simulated world, the shoal-rgbd/1 dataset format, ROS bag import and export."""

__all__ = ["atomic_files", "bag_files", "bag_messages", "bag_tf", "cameras", "config_dicts", "dataset", "export_bag",
           "geometry", "import_bag", "make_world", "paths", "photos", "preview", "render", "simulate", "textures",
           "types", "world"]
