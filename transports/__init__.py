"""transports: Zenoh, CAN (python-can + cantools) and file replay sources/sinks. No model code."""
