# 7-Scenes / 3DMatch: room scale Kinect frames, treated like TUM RGB-D.
inherit_from: tum
