"""Board peripherals: status LED and button on GPIO, the camera-mount accelerometer on I2C."""
