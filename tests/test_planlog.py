"""planlog.py: the MCAP plan log written and read back, its topics and schemas, and its input checks."""

import json
import os

import numpy as np
import pytest
import torch

import planlog
import robot
from conftest import first_throw_of_task, throw_log


@pytest.mark.slow
def test_round_trip_preserves_arrays_plans_metadata_and_attachments(dataset, tmp_path):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 0))
    replan = planlog.PlanMessage(**{**plan.__dict__, "stamp": 1.25, "release_time": plan.release_time + 1e-3,
                                   "model": {"name": "replanned"}})
    metadata = {"command": {"argv": "plan.py --target 1.1 0 0"}, "run": {"seed": 7}}
    attachments = {"model_config.json": {"n_bases": 20, "widths": [64, 64]}}
    path = planlog.write_log(str(tmp_path / "sub" / "dir" / "log.mcap"), t, q, dq, ddq, dddq, [plan, replan],
                            metadata=metadata, attachments=attachments)
    assert os.path.exists(path) and not os.path.exists(path + ".tmp")  # atomic, parents created
    log = planlog.read_log(path)
    np.testing.assert_allclose(log.t, t, atol=1e-9, rtol=0)  # integer nanoseconds
    for name, x in (("q", q), ("dq", dq), ("ddq", ddq), ("dddq", dddq)):
        np.testing.assert_array_equal(getattr(log, name), x, err_msg=name)  # JSON floats round-trip exactly
    tau = robot.inverse_dynamics(*(torch.tensor(x) for x in (q, dq, ddq))).numpy()
    np.testing.assert_allclose(log.effort, tau, atol=1e-12, rtol=0)
    assert len(log.plans) == 2
    for got, want in zip(log.plans, (plan, replan)):
        assert got.stamp == pytest.approx(want.stamp, abs=1e-9)
        assert got.release_time == pytest.approx(want.release_time, abs=1e-9)
        for name in ("target", "release_position", "release_velocity", "predicted_landing",
                     "predicted_error_m", "constraint_margins", "model"):
            assert getattr(got, name) == getattr(want, name), name
    assert log.metadata["command"] == metadata["command"]
    assert log.metadata["run"] == {"seed": "7"}  # MCAP metadata is str -> str
    assert set(log.metadata["versions"]) == {"python", "torch", "numpy", "mcap", "pybullet"}  # added
    assert log.attachments == attachments


def test_file_is_zstd_mcap_with_our_topics_and_foxglove_schemas(far_throw_path):
    from mcap.reader import make_reader

    with open(far_throw_path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().library == "dmmp-throw"
        summary = reader.get_summary()
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        schema_of = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert schema_of == {"/joint_states": "dmmp.JointTrajectoryPoint", "/plan": "dmmp.PlanMessage",
                             "/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate"}
        assert {summary.schemas[c.schema_id].encoding for c in summary.channels.values()} == {"jsonschema"}
        counts = {c.topic: summary.statistics.channel_message_counts[cid]
                  for cid, c in summary.channels.items()}
        assert counts == {"/joint_states": 5001, "/plan": 1, "/tf": 251, "/scene": 1}  # 1 kHz, 50 Hz over 5 s
        tf, scene = [], None
        for _, channel, message in reader.iter_messages(topics=["/tf", "/scene"]):
            msg = json.loads(message.data)
            if channel.topic == "/tf":
                tf.append((message.log_time, msg))
            else:
                scene = msg
    log = planlog.read_log(far_throw_path)
    # /tf: every frame's pose from world; the TCP's rotation and position match FK at that time.
    ns, msg = tf[100]  # t = 2.0 s
    frames = {tr["child_frame_id"]: tr for tr in msg["transforms"]}
    assert set(frames) == set(robot.FRAMES) | {"ball"}
    assert {tr["parent_frame_id"] for tr in frames.values()} == {"world"}
    stamp = frames["tcp"]["timestamp"]
    assert stamp["sec"] * 10**9 + stamp["nsec"] == ns == 2 * 10**9
    kin = robot.forward_kinematics(torch.tensor(log.q[2000]))
    R, p = (x.numpy() for x in kin.frame("tcp"))
    x, y, z, w = (frames["tcp"]["rotation"][k] for k in "xyzw")
    R_q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(R_q, R, atol=1e-12)
    np.testing.assert_allclose([frames["tcp"]["translation"][k] for k in "xyz"], p, atol=1e-12)
    # /scene: the box's top at the target height, the flight ending there near the predicted landing.
    plan = log.plans[-1]
    entities = {e["id"]: e for e in scene["entities"]}
    cube = entities["target"]["cubes"][0]
    assert cube["pose"]["position"]["z"] + cube["size"]["z"] / 2 == pytest.approx(plan.target[2])
    points = entities["flight"]["lines"][0]["points"]
    assert [points[0][k] for k in "xyz"] == pytest.approx(plan.release_position)
    assert [points[-1][k] for k in "xyz"] == pytest.approx(plan.predicted_landing, abs=1e-9)
    assert entities["ball"]["frame_id"] == "ball" and entities["ball"]["frame_locked"] is True


def test_reader_rejects_log_times_that_disagree_with_the_stamps(tmp_path):
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "shifted.mcap"
    joint = {"names": list(robot.JOINT_NAMES), **{k: [0.0] * 7 for k in
             ("position", "velocity", "acceleration", "jerk", "effort")}}
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        try:
            w.start(profile="", library="dmmp-throw")
            cid = w.register_channel("/joint_states", "json",
                                     w.register_schema(planlog.SCHEMA_JOINTS, "jsonschema", b"{}"))
            w.register_channel("/plan", "json", w.register_schema(planlog.SCHEMA_PLAN, "jsonschema", b"{}"))
            for i in range(3):
                stamp = {"sec": 0, "nsec": i * 1_000_000}
                w.add_message(cid, log_time=i * 1_000_000 + (500 if i == 2 else 0), publish_time=0,
                              data=json.dumps({"timestamp": stamp, **joint}).encode())
        finally:
            w.finish()
    with pytest.raises(planlog.LogError, match="log times must equal"):
        planlog.read_log(path)


def test_writer_rejects_bad_inputs_with_errors_naming_them(dataset, tmp_path):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 0))
    path = str(tmp_path / "bad.mcap")
    bad_t = t.copy()
    bad_t[10] += 3e-4
    nan_q = q.copy()
    nan_q[5, 2] = np.nan
    late = planlog.PlanMessage(**{**plan.__dict__, "release_time": 9.0})
    cases = [
        (dict(q=q[:, :6]), r"q must have shape \(L, 7\)"),
        (dict(q=nan_q), "q contains NaN"),
        (dict(t=bad_t), "uniform"),
        (dict(t=t[::5], q=q[::5], dq=dq[::5], ddq=ddq[::5], dddq=dddq[::5]), "200 Hz"),
        (dict(t=t + 0.5), "start at 0"),
        (dict(plans=[]), "at least one|non-empty"),
        (dict(plans=[late]), r"plans\[0\].release_time"),
    ]
    for change, match in cases:
        args = {"t": t, "q": q, "dq": dq, "ddq": ddq, "dddq": dddq, "plans": [plan], **change}
        with pytest.raises(ValueError, match=match):
            planlog.write_log(path, **args)
    assert not os.path.exists(path) and not os.path.exists(path + ".tmp")


# Foxglove's own message classes (foxglove-sdk) reject unknown fields and wrong types, so building
# one from every /tf and /scene message checks them against Foxglove's schema definitions.
def _foxglove(cls_name: str, msg: dict):
    import foxglove.messages as fm

    nested = {"timestamp": fm.Timestamp, "lifetime": fm.Duration, "pose": fm.Pose, "position": fm.Vector3,
              "orientation": fm.Quaternion, "rotation": fm.Quaternion, "translation": fm.Vector3,
              "size": fm.Vector3, "color": fm.Color, "colors": fm.Color, "points": fm.Point3,
              "cubes": fm.CubePrimitive, "spheres": fm.SpherePrimitive, "cylinders": fm.CylinderPrimitive,
              "lines": fm.LinePrimitive, "arrows": fm.ArrowPrimitive,
              "triangles": fm.TriangleListPrimitive,
              "texts": fm.TextPrimitive, "models": fm.ModelPrimitive, "metadata": fm.KeyValuePair,
              "entities": fm.SceneEntity, "deletions": fm.SceneEntityDeletion,
              "transforms": fm.FrameTransform}

    def build(cls, d: dict):
        kwargs = {}
        for k, v in d.items():
            if cls is fm.LinePrimitive and k == "type":
                line_type = fm.LinePrimitiveLineType
                kinds = {x.value: x for x in (line_type.LineStrip, line_type.LineLoop, line_type.LineList)}
                kwargs[k] = kinds[v]
            elif isinstance(v, list) and k in nested:
                kwargs[k] = [build(nested[k], x) for x in v]
            elif isinstance(v, dict):
                kwargs[k] = build(nested[k], v)
            else:
                kwargs[k] = v
        return cls(**kwargs)

    return build(getattr(fm, cls_name), msg)


def test_every_tf_and_scene_message_is_a_valid_foxglove_message_and_draws_the_arm(far_throw_path):
    pytest.importorskip("foxglove")
    from mcap.reader import make_reader

    n = {"/tf": 0, "/scene": 0}
    with open(far_throw_path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["/tf", "/scene"]):
            msg = json.loads(message.data)
            _foxglove("FrameTransforms" if channel.topic == "/tf" else "SceneUpdate", msg)
            n[channel.topic] += 1
            if channel.topic == "/scene":
                arm = [e for e in msg["entities"] if e["id"].startswith("arm/")]
    assert n == {"/tf": 251, "/scene": 1}
    # one entity per SPEC capsule, locked to its link's /tf frame, a cylinder and two end spheres
    assert sorted(e["id"] for e in arm) == sorted(f"arm/{c[0]}" for c in robot.PANDA.capsules)
    for e, (name, frame, r, a, b) in zip(sorted(arm, key=lambda e: e["id"]), sorted(robot.PANDA.capsules)):
        assert e["frame_id"] == frame and e["frame_locked"] is True
        cyl = e["cylinders"][0]
        assert cyl["size"]["z"] == pytest.approx(np.linalg.norm(np.subtract(b, a)))
        assert cyl["size"]["x"] == pytest.approx(2 * r)
        # the cylinder's z axis, rotated by its quaternion, points from A to B
        x, y, z, w = (cyl["pose"]["orientation"][k] for k in "xyzw")
        axis = np.array([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)])
        np.testing.assert_allclose(axis, np.subtract(b, a) / np.linalg.norm(np.subtract(b, a)), atol=1e-12)
        ends = [[s["pose"]["position"][k] for k in "xyz"] for s in e["spheres"]]
        np.testing.assert_allclose(ends, [a, b], atol=1e-12)


def test_the_foxglove_check_rejects_a_misspelled_field():
    pytest.importorskip("foxglove")
    good = {"transforms": [{"parent_frame_id": "world", "child_frame_id": "link1",
                            "translation": {"x": 0.0, "y": 0.0, "z": 0.333},
                            "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}]}
    _foxglove("FrameTransforms", good)
    bad = json.loads(json.dumps(good))
    bad["transforms"][0]["translation"] = {"x": 0.0, "y": 0.0, "zz": 0.333}
    with pytest.raises(TypeError):
        _foxglove("FrameTransforms", bad)


def test_a_log_written_under_the_plan_schemas_earlier_name_still_reads(dataset, tmp_path, monkeypatch):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 0))
    old = str(tmp_path / "old.mcap")
    with monkeypatch.context() as m:  # write as the earlier writer did
        m.setattr(planlog, "SCHEMA_PLAN", "dmmp.Plan")
        m.setattr(planlog, "TOPIC_SCHEMAS", {**planlog.TOPIC_SCHEMAS, planlog.TOPIC_PLAN: "dmmp.Plan"})
        planlog.write_log(old, t, q, dq, ddq, dddq, [plan])
    from mcap.reader import make_reader

    with open(old, "rb") as f:
        names = {s.name for s in make_reader(f).get_summary().schemas.values()}
    assert "dmmp.Plan" in names and planlog.SCHEMA_PLAN not in names
    log = planlog.read_log(old)
    np.testing.assert_array_equal(log.q, q)
    assert log.plans[0].release_time == pytest.approx(plan.release_time)
