"""evlcal.clients: the command line, the client SDK, replay and the simulator."""
