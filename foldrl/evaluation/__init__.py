"""The evaluation protocol, the success measure's calibration, learning curves and the pictures of results."""
