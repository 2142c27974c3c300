"""Data in and out: ``frame`` (one sweep with its pose and labels), ``io`` (point files, sequences
and manifests), ``bag`` (ROS bags) and ``locations`` (where the real lidar data lives)."""
