"""What tests, benchmarks and experiments use to drive the product from outside: a MAVLink
test client, the simulated bridge behind a pty, paced and UDP relays, synthetic ground truth.
Nothing in the daemon, the SITL, the bridge or the control core imports this package."""
