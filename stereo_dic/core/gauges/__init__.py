"""Virtual gauges on the measured grid: extensometers, strain gauges, point probes and field
statistics (``definitions``: what they are; ``grid``: where they lie, interpolation;
``evaluate``: their values and uncertainties at one pair; ``gauge_set``: the named set, its
channels; ``load``: the testing machine's load paired to the pairs; ``curve``: the load-strain
curve as an image; ``fast``: the point gauges at the camera rate). ROS-free; docs/gauges.md."""
