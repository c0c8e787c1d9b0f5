import os

# OpenCV's bound on a decoded image, checked on the decoder's own header before it allocates:
# read once, when cv2 loads, so set here, before any module of the app imports it. It backs
# ``app.vision.decode``'s probe (DecodeConfig.max_pixels) should the two read different headers.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", "50000000")
