"""Camera frame sources of the hardware block: ``read() -> (frame BGR uint8 or None, capture
time [s, time.monotonic])``.

cv2.VideoCapture (a device index, a video file or a GStreamer pipeline), pypylon (when
importable), or frames another thread puts (:class:`QueueSource`: the in-process emulator).
"""

import queue
import time

from magman_drake.hardware.coil_protocol import HardwareError


class FrameSource:
    """``read() -> (frame BGR uint8 or None, capture time [s, time.monotonic])``; ``close()``."""

    def read(self):
        raise NotImplementedError

    def close(self):
        pass


class OpenCVSource(FrameSource):
    """cv2.VideoCapture of a device index ("0"), a video file or a GStreamer pipeline (contains "!")."""

    def __init__(self, source: str, width: int = 0, height: int = 0, fps: float = 0.0,
                 config_path: str = "systems/hardware.yaml"):
        import cv2

        src = source.strip()
        if src.isdigit():
            cap = cv2.VideoCapture(int(src))
            if width:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        elif "!" in src:
            cap = cv2.VideoCapture(src, cv2.CAP_GSTREAMER)
        else:
            cap = cv2.VideoCapture(src)
        if not cap.isOpened():
            raise HardwareError(f"{config_path}: hardware.camera.source: cannot open {source!r}")
        self.cap = cap
        self.is_file = not src.isdigit() and "!" not in src
        self.period = 1.0 / fps if (self.is_file and fps > 0) else 0.0
        self._next = time.monotonic()

    def read(self):
        if self.period:
            delay = self._next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            self._next = max(self._next + self.period, time.monotonic() - self.period)
        ok, frame = self.cap.read()
        return (frame if ok else None), time.monotonic()

    def close(self):
        self.cap.release()


class PylonSource(FrameSource):
    """Basler camera through pypylon (only when importable); ``source`` = serial number or ""."""

    def __init__(self, source: str = "", config_path: str = "systems/hardware.yaml"):
        try:
            from pypylon import pylon
        except ImportError:
            raise HardwareError(f"{config_path}: hardware.camera.backend: pypylon is not installed") from None
        self._pylon = pylon
        try:
            factory = pylon.TlFactory.GetInstance()
            if source:
                info = pylon.DeviceInfo()
                info.SetSerialNumber(source)
                dev = factory.CreateDevice(info)
            else:
                dev = factory.CreateFirstDevice()
            self.cam = pylon.InstantCamera(dev)
            self.cam.Open()
            self.cam.StartGrabbing(pylon.GrabStrategy_LatestImageOnly)
            self.conv = pylon.ImageFormatConverter()
            self.conv.OutputPixelFormat = pylon.PixelType_BGR8packed
        except Exception as e:
            raise HardwareError(f"{config_path}: hardware.camera.source: cannot open Basler camera "
                                f"{source or '(first)'} ({str(e).splitlines()[0]})") from None

    def read(self):
        res = self.cam.RetrieveResult(1000, self._pylon.TimeoutHandling_Return)
        t = time.monotonic()
        if res is None or not res.GrabSucceeded():
            return None, t
        frame = self.conv.Convert(res).GetArray()
        res.Release()
        return frame, t

    def close(self):
        try:
            self.cam.StopGrabbing()
            self.cam.Close()
        except Exception:
            pass


class QueueSource(FrameSource):
    """In-process frames: another thread calls ``put(frame, t)``; only the newest frames are kept."""

    def __init__(self, maxsize: int = 2, timeout_s: float = 0.2):
        self.q = queue.Queue(maxsize=maxsize)
        self.timeout = timeout_s
        self.closed = False

    def put(self, frame, t):
        while True:
            try:
                self.q.put_nowait((frame, t))
                return
            except queue.Full:
                try:
                    self.q.get_nowait()
                except queue.Empty:
                    pass

    def read(self):
        try:
            return self.q.get(timeout=self.timeout)
        except queue.Empty:
            return None, time.monotonic()

    def close(self):
        self.closed = True


def open_frame_source(cam, config_path: str = "systems/hardware.yaml", frame_queue=None) -> FrameSource:
    """The FrameSource of a CameraConfig ``cam`` (``frame_queue`` for the emulator backend)."""
    if cam.backend == "opencv":
        return OpenCVSource(cam.source, cam.width, cam.height, cam.fps, config_path)
    if cam.backend == "pypylon":
        return PylonSource(cam.source, config_path)
    if cam.backend == "emulator":
        if frame_queue is None:
            raise HardwareError(f"{config_path}: hardware.camera.backend: 'emulator' needs kind: emulated")
        return frame_queue
    raise HardwareError(f"{config_path}: hardware.camera.backend: must be opencv, pypylon or emulator, "
                        f"got {cam.backend!r}")
