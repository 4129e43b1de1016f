"""The Dynamixel driver: Protocol 2.0 codec, the XM430-W350 control table, the Model Q's bus backend with safety."""
