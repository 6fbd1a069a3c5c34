#!/usr/bin/python3
"""Reads what facecompose says about each frame, from Python (PyGObject):

    python3 pipelines/landmarks.py VIDEO

prints, per frame, the tracker's state from the element message and the face region
and first landmarks from the buffer's GstVideoRegionOfInterestMeta. On Debian 12:
apt-get install python3-gi gir1.2-gst-plugins-base-1.0; the plugin installed
(scripts/install.sh) or GST_PLUGIN_PATH set to its folder.
"""

import sys
import warnings

import gi

gi.require_version("Gst", "1.0")
gi.require_version("GstVideo", "1.0")
from gi.repository import GLib, Gst, GstVideo  # noqa: E402

warnings.filterwarnings("ignore", "GObject.ValueArray", DeprecationWarning)


def face_meta(buffer):
    """The face ROI meta's rectangle and `facecompose` parameter, or None."""
    # Tracked faces carry a meta of type "face"; ids count from 0.
    for meta_id in range(8):
        meta = GstVideo.buffer_get_video_region_of_interest_meta_id(buffer, meta_id)
        if meta is None:
            continue
        if GLib.quark_to_string(meta.roi_type) == "face":
            return (meta.x, meta.y, meta.w, meta.h), meta.get_param("facecompose")
    return None


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    Gst.init(None)
    pipeline = Gst.parse_launch(
        "filesrc name=src ! decodebin ! videoconvert ! "
        "facecompose name=fc post-messages=true ! fakesink name=sink sync=false"
    )
    pipeline.get_by_name("src").set_property("location", sys.argv[1])
    frames = {"count": 0, "tracked": 0}

    def on_buffer(_pad, info):
        found = face_meta(info.get_buffer())
        frames["count"] += 1
        if found is not None:
            frames["tracked"] += 1
            (x, y, w, h), param = found
            # A flat array x0, y0, x1, y1, … in frame pixels (GValueArray is the only
            # way to it without the GStreamer Python overrides).
            ok, landmarks = param.get_array("landmarks")
            first = [landmarks.get_nth(i) for i in range(2)] if ok else []
            print(f"frame {frames['count'] - 1}: face at {x},{y} {w}x{h}, point 0 at {first}")
        return Gst.PadProbeReturn.OK

    pipeline.get_by_name("sink").get_static_pad("sink").add_probe(
        Gst.PadProbeType.BUFFER, on_buffer
    )
    pipeline.set_state(Gst.State.PLAYING)
    bus = pipeline.get_bus()
    states = {}
    while True:
        msg = bus.timed_pop_filtered(
            Gst.CLOCK_TIME_NONE,
            Gst.MessageType.ELEMENT | Gst.MessageType.EOS | Gst.MessageType.ERROR,
        )
        if msg.type == Gst.MessageType.ERROR:
            err, _ = msg.parse_error()
            pipeline.set_state(Gst.State.NULL)
            sys.exit(f"error: {err.message}")
        if msg.type == Gst.MessageType.EOS:
            break
        s = msg.get_structure()
        if s is not None and s.get_name() == "facecompose":
            state = s.get_string("state")
            states[state] = states.get(state, 0) + 1
    pipeline.set_state(Gst.State.NULL)
    print(f"{frames['count']} frames, {frames['tracked']} with a face meta; messages: {states}")


if __name__ == "__main__":
    main()
