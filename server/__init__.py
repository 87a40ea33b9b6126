"""The xrloc daemon and its command line: ports, pipeline, MAC controller, API, stream, store, emulator."""
