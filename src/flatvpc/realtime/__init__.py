"""Real-time layer: the Khepera II serial driver, a simulated robot and a pty emulator."""
