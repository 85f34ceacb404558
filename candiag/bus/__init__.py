"""The bus edge: python-can frame sources, bus restarts, CANopen node
reinitialisation."""
