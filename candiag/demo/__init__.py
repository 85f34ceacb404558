"""The demo: the emulated robot of models/robot.yaml, live, with the agent."""
