"""The services: the gateway (source to UDP), the decoder (UDP to sinks) and systemd glue."""
