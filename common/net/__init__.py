"""Network drivers: the only modules that open sockets (UDP, ZeroMQ RADIO/DISH, status REQ/REP, CPM PUB)."""
