"""Serial gripper tests: protocols, the owner-thread link and both backends against emulators."""
