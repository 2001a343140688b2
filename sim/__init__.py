"""Duckietown simulator bridge: gym-duckietown runs in its own venv (.simvenv, `bash sim/setup.sh`)
as a server process (server.py); the main venv talks to it through `sim.client.SimClient`."""
