"""Test doubles shared by the hardware tests."""


class FakePort:
    """A serial port stand-in that records writes and can be 'unplugged'."""

    def __init__(self):
        self.writes = []
        self.unplugged = False
        self.closed = False

    def write(self, data):
        if self.unplugged:
            raise OSError(5, "Input/output error")
        self.writes.append(bytes(data))

    def flush(self):
        pass

    def close(self):
        self.closed = True
