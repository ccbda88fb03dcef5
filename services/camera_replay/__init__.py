"""The camera feed: replays an MCAP recording (or later the live simulated world) onto the bus as depth frames, camera info, body frames and truth."""
