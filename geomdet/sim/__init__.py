"""Pick simulation (`geomdet sim pick`, needs the ``sim`` extra: PyBullet): a Franka Panda clears seeded tabletop
scenes of YCB objects using only the replies of `geomdet serve`. world: the cell and its objects; camera: the
simulated Kinect; arm: the Panda and its suction cup; controller: what the arm knows (detect replies only);
pick: scenes, verdicts, the results table and the command line. See docs/sim.md."""
