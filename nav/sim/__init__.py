"""Duckietown simulator bridge: gym-duckietown runs in its own venv (.simvenv, `bash nav/sim/setup.sh`)
as a server process (server.py); the main venv talks to it through `nav.sim.client.SimClient`."""
