"""Components shared by the vehicle, the link shaper, the cloud and the offline tools."""
