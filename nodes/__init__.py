"""zslam processes: thin Zenoh adapters around pure logic, the launcher, replay and the CLI."""
