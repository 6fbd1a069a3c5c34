#!/usr/bin/python3
"""Reads what facecompose says about each frame, from Python (PyGObject):

    python3 pipelines/landmarks.py VIDEO

prints, per frame, each tracked face's region and first landmark from the buffer's
GstVideoRegionOfInterestMeta (one per face, its id the face's), and at the end the
tracker's states from the element messages. On Debian 12:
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


def face_metas(buffer, ids):
    """The face ROI metas of the faces `ids`: (id, rectangle, `facecompose` parameter)."""
    found = []
    for face_id in ids:
        meta = GstVideo.buffer_get_video_region_of_interest_meta_id(buffer, face_id)
        if meta is not None and GLib.quark_to_string(meta.roi_type) == "face":
            found.append((face_id, (meta.x, meta.y, meta.w, meta.h), meta.get_param("facecompose")))
    return found


def tracked_ids(structure):
    """The ids of the faces a `facecompose` message lists in `faces`."""
    ok, faces = structure.get_array("faces")
    if not ok:
        return []
    return [faces.get_nth(i).get_uint("id")[1] for i in range(faces.n_values)]


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    Gst.init(None)
    pipeline = Gst.parse_launch(
        "filesrc name=src ! decodebin ! videoconvert ! "
        "facecompose name=fc post-messages=true ! fakesink name=sink sync=false"
    )
    pipeline.get_by_name("src").set_property("location", sys.argv[1])
    frames = {"count": 0, "tracked": 0, "ids": []}

    # The element posts its message for a frame from the streaming thread before it
    # passes the frame on: a sync handler sees the frame's face ids before the probe
    # sees the frame.
    def on_sync_message(_bus, msg):
        s = msg.get_structure()
        if s is not None and s.get_name() == "facecompose":
            frames["ids"] = tracked_ids(s)

    def on_buffer(_pad, info):
        faces = face_metas(info.get_buffer(), frames["ids"])
        frames["count"] += 1
        if faces:
            frames["tracked"] += 1
        for face_id, (x, y, w, h), param in faces:
            # A flat array x0, y0, x1, y1, … in frame pixels (GValueArray is the only
            # way to it without the GStreamer Python overrides).
            ok, landmarks = param.get_array("landmarks")
            first = [landmarks.get_nth(i) for i in range(2)] if ok else []
            print(f"frame {frames['count'] - 1}: face {face_id} at {x},{y} {w}x{h}, point 0 at {first}")
        return Gst.PadProbeReturn.OK

    pipeline.get_by_name("sink").get_static_pad("sink").add_probe(
        Gst.PadProbeType.BUFFER, on_buffer
    )
    bus = pipeline.get_bus()
    bus.enable_sync_message_emission()
    bus.connect("sync-message::element", on_sync_message)
    pipeline.set_state(Gst.State.PLAYING)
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
