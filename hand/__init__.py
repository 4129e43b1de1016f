"""Mode actions in, motion out: the Model Q description and gait library, Dynamixel driver, bus emulator, sim."""
