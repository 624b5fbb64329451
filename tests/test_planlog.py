"""planlog.py (with planlog_format.py and planlog_scene.py): the MCAP plan log written and read
back, its topics and schemas, the robot it records, and its input checks."""

import json
import os

import numpy as np
import pytest
import torch

import planlog
import planlog_format
import planlog_scene
import robot
import robots
from conftest import first_throw_of_task, panda_log_robot, throw_log

PANDA = robots.PANDA


@pytest.mark.slow
def test_round_trip_preserves_arrays_plans_metadata_and_attachments(dataset, tmp_path):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 0))
    replan = planlog.PlanMessage(**{**plan.__dict__, "stamp": 1.25, "release_time": plan.release_time + 1e-3,
                                   "model": {"name": "replanned"}})
    metadata = {"command": {"argv": "plan.py --target 1.1 0 0"}, "run": {"seed": 7}}
    attachments = {"model_config.json": {"n_bases": 20, "widths": [64, 64]}}
    path = planlog.write_log(str(tmp_path / "sub" / "dir" / "log.mcap"), t, q, dq, ddq, dddq, [plan, replan],
                             metadata=metadata, attachments=attachments, **panda_log_robot())
    assert os.path.exists(path) and not os.path.exists(path + ".tmp")  # atomic, parents created
    log = planlog.read_log(path)
    np.testing.assert_allclose(log.t, t, atol=1e-9, rtol=0)  # integer nanoseconds
    for name, x in (("q", q), ("dq", dq), ("ddq", ddq), ("dddq", dddq)):
        np.testing.assert_array_equal(getattr(log, name), x, err_msg=name)  # float64 on the wire, exactly
    tau = robot.inverse_dynamics(*(torch.tensor(x) for x in (q, dq, ddq)), PANDA.model).numpy()
    np.testing.assert_allclose(log.effort, tau, atol=1e-12, rtol=0)
    assert (log.robot, log.robot_fingerprint, log.joint_names, log.robot_note) == (
        "panda", PANDA.fingerprint(), PANDA.joint_names, "")
    assert len(log.plans) == 2
    for got, want in zip(log.plans, (plan, replan)):
        assert got.stamp == pytest.approx(want.stamp, abs=1e-9)
        assert got.release_time == pytest.approx(want.release_time, abs=1e-9)
        for name in ("target", "release_position", "release_velocity", "predicted_landing",
                     "predicted_error_m", "constraint_margins", "model"):
            assert getattr(got, name) == getattr(want, name), name
    assert log.metadata["command"] == metadata["command"]
    assert log.metadata["run"] == {"seed": "7"}  # MCAP metadata is str -> str
    assert set(log.metadata["versions"]) == {"python", "torch", "numpy", "mcap", "foxglove-sdk", "protobuf",
                                             "pybullet"}  # added
    assert log.metadata["format"] == {"planlog": planlog.FORMAT, "library": "dmmp-throw"}
    assert log.metadata["robot"] == {"name": "panda", "fingerprint": PANDA.fingerprint(),
                                     "joint_names": json.dumps([f"panda_joint{i}" for i in range(1, 8)])}
    assert log.attachments == attachments


def _protobuf_class(name: str, files: bytes):
    """protobuf's own message class for ``name`` from a serialised FileDescriptorSet."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(files).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _foxglove_messages(path, topic: str):
    """[(log time, message)] of ``topic``, decoded by protobuf with the schema foxglove-sdk ships
    (not the file's copy, which must equal it)."""
    import foxglove.messages as fm
    from mcap.reader import make_reader

    kind = {"/tf": fm.FrameTransforms, "/scene": fm.SceneUpdate}[topic]
    schema = kind.get_schema()
    cls = _protobuf_class(schema.name, schema.data)
    out = []
    with open(path, "rb") as f:
        for file_schema, channel, message in make_reader(f, validate_crcs=True).iter_messages(topics=[topic]):
            assert (file_schema.name, file_schema.encoding, channel.message_encoding) == (
                schema.name, "protobuf", "protobuf")
            assert bytes(file_schema.data) == bytes(schema.data)  # Foxglove's own schema, byte for byte
            out.append((message.log_time, cls.FromString(message.data)))
    return out


def test_file_is_lz4_mcap_with_our_topics_and_foxglove_schemas(far_throw_path):
    from mcap.reader import make_reader

    with open(far_throw_path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        assert reader.get_header().library.startswith("foxglove-sdk")
        summary = reader.get_summary()
        assert {c.compression for c in summary.chunk_indexes} == {"lz4"}
        schema_of = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert schema_of == {"/joint_states": "dmmp.JointTrajectoryPoint", "/plan": "dmmp.PlanMessage",
                             "/tf": "foxglove.FrameTransforms", "/scene": "foxglove.SceneUpdate"}
        encoding_of = {c.topic: (summary.schemas[c.schema_id].encoding, c.message_encoding)
                       for c in summary.channels.values()}
        assert encoding_of == {"/joint_states": ("protobuf", "protobuf"), "/plan": ("jsonschema", "json"),
                               "/tf": ("protobuf", "protobuf"), "/scene": ("protobuf", "protobuf")}
        counts = {c.topic: summary.statistics.channel_message_counts[cid]
                  for cid, c in summary.channels.items()}
        assert counts == {"/joint_states": 5001, "/plan": 1, "/tf": 251, "/scene": 1}  # 1 kHz, 50 Hz over 5 s
    tf = _foxglove_messages(far_throw_path, "/tf")
    (_, scene), = _foxglove_messages(far_throw_path, "/scene")
    log = planlog.read_log(far_throw_path)
    # /tf: every frame's pose from world; the TCP's rotation and position match FK at that time.
    ns, msg = tf[100]  # t = 2.0 s
    frames = {tr.child_frame_id: tr for tr in msg.transforms}
    assert set(frames) == set(robot.FRAMES) | {"ball"}
    assert {tr.parent_frame_id for tr in frames.values()} == {"world"}
    stamp = frames["tcp"].timestamp
    assert stamp.seconds * 10**9 + stamp.nanos == ns == 2 * 10**9
    kin = robot.forward_kinematics(torch.tensor(log.q[2000]), PANDA.model)
    R, p = (x.numpy() for x in kin.frame("tcp"))
    r = frames["tcp"].rotation
    x, y, z, w = r.x, r.y, r.z, r.w
    R_q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                    [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                    [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(R_q, R, atol=1e-12)
    tr = frames["tcp"].translation
    np.testing.assert_allclose([tr.x, tr.y, tr.z], p, atol=1e-12)
    # /scene: the box's top at the target height, the flight ending there near the predicted landing.
    plan = log.plans[-1]
    entities = {e.id: e for e in scene.entities}
    cube = entities["target"].cubes[0]
    assert cube.pose.position.z + cube.size.z / 2 == pytest.approx(plan.target[2])
    points = entities["flight"].lines[0].points
    assert [points[0].x, points[0].y, points[0].z] == pytest.approx(plan.release_position)
    assert [points[-1].x, points[-1].y, points[-1].z] == pytest.approx(plan.predicted_landing, abs=1e-9)
    assert entities["ball"].frame_id == "ball" and entities["ball"].frame_locked is True


@pytest.mark.parametrize("names", [PANDA.joint_names, robots.FR3.joint_names, ("a", "bé", "c" * 127)])
def test_joint_states_are_the_bytes_protobufs_own_serialiser_writes(names):
    """The vectorised encoder against protobuf's message class for the schema in the file."""
    cls = _protobuf_class(planlog.SCHEMA_JOINTS, planlog.joint_state_schema())
    ns = np.array([0, 1_000_000, 2_097_152_000, 999_000_000, 10**9, 10**9 + 5, 3 * 10**9 + 268_435_456,
                   127 * 10**9, 128 * 10**9 + 1])
    rng = np.random.default_rng(0)
    J = len(names)
    columns = tuple(rng.normal(size=(ns.shape[0], J)) * 10.0 ** rng.integers(-300, 300, size=(1, J))
                    for _ in planlog.JOINT_FIELDS)
    got = planlog.encode_joint_states(ns, columns, names)
    for i, n in enumerate(ns.tolist()):
        fields = {k: c[i].tolist() for k, c in zip(planlog.JOINT_FIELDS, columns)}
        m = cls(names=list(names), **fields)
        m.timestamp.seconds, m.timestamp.nanos = n // 10**9, n % 10**9
        assert got[i] == m.SerializeToString(), f"sample {i} at {n} ns"
        back = cls.FromString(got[i])
        assert back.timestamp.seconds * 10**9 + back.timestamp.nanos == n
        for k, c in zip(planlog.JOINT_FIELDS, columns):
            assert list(getattr(back, k)) == c[i].tolist(), k


def test_frame_transforms_are_the_bytes_foxglove_sdks_own_encoder_writes():
    """The vectorised /tf encoder against foxglove-sdk's FrameTransforms(...).encode(), message by
    message: zero and negative-zero coordinates (omitted), identity rotations, stamps at whole
    seconds, at 0 and with long varints, and frames of several name lengths."""
    import foxglove.messages as fm

    ns = np.array([0, 20_000_000, 10**9, 10**9 + 5, 3 * 10**9 + 268_435_456, 127 * 10**9, 128 * 10**9 + 1])
    children = ("link0", "a", "tcp", "bé", "c" * 60)
    rng = np.random.default_rng(1)
    p = rng.normal(size=(ns.shape[0], len(children), 3))
    quat = rng.normal(size=(ns.shape[0], len(children), 4))
    p[:, 0] = 0.0  # a frame at the origin, unrotated
    quat[:, 0] = (0.0, 0.0, 0.0, 1.0)
    p[1, 1, 1], p[2, 2] = -0.0, (0.0, -0.0, 1e-300)
    quat[3, 3, :3] = 0.0
    got = planlog_format.encode_frame_transforms(ns, "world", children, p, quat)
    for k, n in enumerate(ns.tolist()):
        stamp = fm.Timestamp(sec=n // 10**9, nsec=n % 10**9)
        want = fm.FrameTransforms(transforms=[fm.FrameTransform(
            timestamp=stamp, parent_frame_id="world", child_frame_id=c,
            translation=fm.Vector3(x=x[0], y=x[1], z=x[2]),
            rotation=fm.Quaternion(x=r[0], y=r[1], z=r[2], w=r[3]))
            for c, x, r in zip(children, p[k].tolist(), quat[k].tolist())]).encode()
        assert got[k] == want, f"message {k} at {n} ns"


def test_logs_written_one_after_another_each_hold_only_their_own_messages(dataset, tmp_path):
    """The writer's channels are made once per process and reused: each file still gets its
    own schemas, channels and messages, and nothing of the file before."""
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 0))
    t2, q2, dq2, ddq2, dddq2, plan2 = throw_log(dataset, first_throw_of_task(dataset, 3))
    a = planlog.write_log(str(tmp_path / "a.mcap"), t, q, dq, ddq, dddq, [plan], **panda_log_robot())
    b = planlog.write_log(str(tmp_path / "b.mcap"), t2, q2, dq2, ddq2, dddq2, [plan2], **panda_log_robot())
    la, lb = planlog.read_log(a), planlog.read_log(b)
    np.testing.assert_array_equal(la.q, q)
    np.testing.assert_array_equal(lb.q, q2)
    assert la.plans[0].target == plan.target and lb.plans[0].target == plan2.target
    assert len(la.plans) == len(lb.plans) == 1


def test_a_format_1_json_log_still_reads_as_the_pandas():
    """tests/data/format1_json.mcap: a log as the JSON writer wrote it (cut to 0.3 s), before logs
    recorded their robot: it is the Panda's, and the log says why."""
    log = planlog.read_log(os.path.join(os.path.dirname(__file__), "data", "format1_json.mcap"))
    assert log.q.shape == (301, 7) and log.t[-1] == pytest.approx(0.3)
    tau = robot.inverse_dynamics(*(torch.tensor(x) for x in (log.q, log.dq, log.ddq)), PANDA.model).numpy()
    np.testing.assert_allclose(log.effort, tau, atol=1e-9, rtol=0)
    assert log.plans[0].release_time == pytest.approx(0.25)
    assert "format" not in log.metadata and "versions" in log.metadata and "robot" not in log.metadata
    assert (log.robot, log.robot_fingerprint) == ("panda", "")
    assert log.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    assert "before robots were recorded" in log.robot_note


def test_a_log_whose_compressed_chunk_is_damaged_is_refused_as_corrupt(far_throw_path, tmp_path):
    """Bytes flipped inside a compressed chunk (at its start and in its middle) make a LogError
    saying that a data chunk fails its check, not the compression library's own error."""
    from mcap.reader import make_reader

    with open(far_throw_path, "rb") as f:
        chunk = make_reader(f, validate_crcs=True).get_summary().chunk_indexes[0]
    blob = open(far_throw_path, "rb").read()
    for where in (chunk.chunk_start_offset + 60, chunk.chunk_start_offset + chunk.chunk_length // 2):
        damaged = bytearray(blob)
        damaged[where:where + 16] = bytes(b ^ 0xFF for b in damaged[where:where + 16])
        path = tmp_path / f"damaged_{where}.mcap"
        path.write_bytes(bytes(damaged))
        with pytest.raises(planlog.LogError, match="corrupt MCAP file: a data chunk fails its check"):
            planlog.read_log(path)


def test_a_corrupt_joint_state_message_is_refused_naming_the_problem(far_throw_path, tmp_path):
    """Garbage in a /joint_states message fails protobuf's decode, reported as a LogError."""
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    good = planlog.read_log(far_throw_path)
    path = str(tmp_path / "garbage.mcap")
    context = foxglove.Context()
    writer = foxglove.open_mcap(path, context=context, writer_options=MCAPWriteOptions(compression_threads=0))
    joints = foxglove.Channel("/joint_states", message_encoding="protobuf", context=context,
                              schema=foxglove.Schema(name=planlog.SCHEMA_JOINTS, encoding="protobuf",
                                                     data=planlog.joint_state_schema()))
    plan_schema = foxglove.Schema(name=planlog.SCHEMA_PLAN, encoding="jsonschema", data=b"{}")
    plans = foxglove.Channel("/plan", message_encoding="json", context=context, schema=plan_schema)
    plans.log(json.dumps(planlog.plan_json(good.plans[0], 0)).encode(), log_time=0)
    for i in range(3):
        joints.log(b"\x1a\xff\xff\xff", log_time=i * 1_000_000)  # a packed field longer than the message
    writer.close()
    with pytest.raises(planlog.LogError, match="does not decode with its protobuf schema"):
        planlog.read_log(path)


def test_reader_rejects_log_times_that_disagree_with_the_stamps(tmp_path):
    from mcap.writer import CompressionType, Writer

    path = tmp_path / "shifted.mcap"
    joint = {"names": list(PANDA.joint_names), **{k: [0.0] * 7 for k in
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
        (dict(robot_name="ur5"), "robot_name: unknown robot 'ur5'; accepted: panda, fr3"),
        (dict(robot_fingerprint=""), "robot_fingerprint must be"),
        (dict(joint_names=PANDA.joint_names[:6]), "joint_names must be 7 distinct names"),
        (dict(joint_names=("j",) * 7), "joint_names must be 7 distinct names"),
    ]
    for change, match in cases:
        args = {"t": t, "q": q, "dq": dq, "ddq": ddq, "dddq": dddq, "plans": [plan], **panda_log_robot(),
                **change}
        with pytest.raises(ValueError, match=match):
            planlog.write_log(path, **args)
    assert not os.path.exists(path) and not os.path.exists(path + ".tmp")
    with pytest.raises(TypeError, match="robot_name"):  # the robot is required: no default
        planlog.write_log(path, t, q, dq, ddq, dddq, [plan])


def test_every_tf_and_scene_message_decodes_with_foxglove_schemas_and_draws_the_arm(far_throw_path):
    tf = _foxglove_messages(far_throw_path, "/tf")
    scene = _foxglove_messages(far_throw_path, "/scene")
    assert (len(tf), len(scene)) == (251, 1)
    for ns, msg in tf:  # 13 frames each, every one stamped with its log time, unit quaternions
        assert len(msg.transforms) == len(robot.FRAMES) + 1
        for tr in msg.transforms:
            assert tr.timestamp.seconds * 10**9 + tr.timestamp.nanos == ns
            r = tr.rotation
            assert r.x * r.x + r.y * r.y + r.z * r.z + r.w * r.w == pytest.approx(1.0, abs=1e-12)
    arm = [e for e in scene[0][1].entities if e.id.startswith("arm/")]
    # one entity per SPEC capsule, locked to its link's /tf frame, a cylinder and two end spheres
    capsules = PANDA.model.capsules
    assert sorted(e.id for e in arm) == sorted(f"arm/{c[0]}" for c in capsules)
    for e, (name, frame, r, a, b) in zip(sorted(arm, key=lambda e: e.id), sorted(capsules)):
        assert e.frame_id == frame and e.frame_locked is True
        cyl = e.cylinders[0]
        assert cyl.size.z == pytest.approx(np.linalg.norm(np.subtract(b, a)))
        assert cyl.size.x == pytest.approx(2 * r)
        # the cylinder's z axis, rotated by its quaternion, points from A to B
        o = cyl.pose.orientation
        x, y, z, w = o.x, o.y, o.z, o.w
        axis = np.array([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)])
        np.testing.assert_allclose(axis, np.subtract(b, a) / np.linalg.norm(np.subtract(b, a)), atol=1e-12)
        ends = [[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in e.spheres]
        np.testing.assert_allclose(ends, [a, b], atol=1e-12)


def test_quaternions_match_rotation_matrices_in_every_shepperd_branch():
    """The vectorised matrix -> quaternion against the closed-form rotation of its quaternion."""
    rng = np.random.default_rng(1)
    quats = rng.normal(size=(400, 4))
    quats[:4] = np.eye(4)  # each of the four branches' exact case
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    x, y, z, w = quats.T
    R = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                  np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                  np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)
    got = planlog_scene.quaternion(R)
    want = quats * np.where(quats[:, 3:] >= 0, 1.0, -1.0)
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_a_log_written_under_the_plan_schemas_earlier_name_still_reads(dataset, tmp_path, monkeypatch):
    t, q, dq, ddq, dddq, plan = throw_log(dataset, first_throw_of_task(dataset, 0))
    old = str(tmp_path / "old.mcap")
    with monkeypatch.context() as m:  # write as the earlier writer did
        m.setattr(planlog_format, "SCHEMA_PLAN", "dmmp.Plan")
        planlog._sink.cache_clear()  # the channels are made once per process: remake them under the old name
        try:
            planlog.write_log(old, t, q, dq, ddq, dddq, [plan], **panda_log_robot())
        finally:
            planlog._sink.cache_clear()
    from mcap.reader import make_reader

    with open(old, "rb") as f:
        names = {s.name for s in make_reader(f).get_summary().schemas.values()}
    assert "dmmp.Plan" in names and planlog.SCHEMA_PLAN not in names
    log = planlog.read_log(old)
    np.testing.assert_array_equal(log.q, q)
    assert log.plans[0].release_time == pytest.approx(plan.release_time)


def _fr3_motion(n: int = 600) -> tuple:
    """(t, q, dq, ddq, dddq) at 1 kHz: the FR3 at its ready pose, every joint swinging by 0.2 sin(2 pi t)."""
    t = np.arange(n) / 1000.0
    w = 2 * np.pi
    phase = np.arange(1, 8)[None, :] * 0.3  # a different phase per joint
    s = np.sin(w * t[:, None] + phase)
    c = np.cos(w * t[:, None] + phase)
    q = np.asarray(robots.FR3.ready)[None, :] + 0.2 * s
    return t, q, 0.2 * w * c, -0.2 * w**2 * s, -0.2 * w**3 * c


def _plan_message(t_end: float) -> planlog.PlanMessage:
    return planlog.PlanMessage(stamp=0.0, target=(1.5, 0.0, 0.1), release_time=0.5 * t_end,
                               release_position=(0.5, 0.0, 0.6), release_velocity=(2.0, 0.0, 2.0),
                               predicted_landing=(1.5, 0.0, 0.1), predicted_error_m=0.0,
                               constraint_margins={"PVL": -0.2}, model={"name": "test"})


def test_a_log_records_its_robot_and_reads_it_back_with_that_robots_names_and_torques(tmp_path, bullet):
    """An FR3 log: the robot record, the /joint_states names (decoded by protobuf from the file's
    own schema) and the effort the writer computes, against PyBullet's inverse dynamics on a URDF
    of the FR3's inertials."""
    from mcap.reader import make_reader

    fr3 = robots.FR3
    t, q, dq, ddq, dddq = _fr3_motion()
    path = planlog.write_log(str(tmp_path / "fr3.mcap"), t, q, dq, ddq, dddq, [_plan_message(t[-1])],
                             robot_name=fr3.name, robot_fingerprint=fr3.fingerprint(),
                             joint_names=fr3.joint_names)
    log = planlog.read_log(path)
    assert (log.robot, log.robot_fingerprint, log.robot_note) == ("fr3", fr3.fingerprint(), "")
    assert log.joint_names == tuple(f"fr3_joint{i}" for i in range(1, 8))
    assert json.loads(log.metadata["robot"]["joint_names"]) == [f"fr3_joint{i}" for i in range(1, 8)]
    np.testing.assert_array_equal(log.q, q)
    with open(path, "rb") as f:
        for schema, _, message in make_reader(f).iter_messages(topics=["/joint_states"]):
            m = _protobuf_class(schema.name, schema.data).FromString(message.data)
            assert list(m.names) == [f"fr3_joint{i}" for i in range(1, 8)]
            break
    # The effort is the FR3's: PyBullet's Featherstone on the FR3's inertials, at every 50th sample.
    p, client = bullet
    p.setGravity(0, 0, -9.81, physicsClientId=client)  # SPEC section 3
    urdf = tmp_path / "fr3_inertials.urdf"
    urdf.write_text(robot.urdf_text(fr3.model, fr3.joint_names))
    body = p.loadURDF(str(urdf), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                      physicsClientId=client)
    rows = range(0, t.shape[0], 50)
    want = np.array([p.calculateInverseDynamics(body, q[i].tolist(), dq[i].tolist(), ddq[i].tolist(),
                                                physicsClientId=client) for i in rows])
    np.testing.assert_allclose(log.effort[list(rows)], want, atol=1e-6, rtol=0)
    panda = robot.inverse_dynamics(*(torch.tensor(x) for x in (q, dq, ddq)), PANDA.model).numpy()
    assert np.abs(log.effort - panda).max() > 0.5  # the Panda's inertials give other torques (0.8 N m here)


def test_a_format_2_log_without_a_robot_record_reads_as_the_pandas(far_throw_path, tmp_path):
    """A copy of a log with every record but the robot one, as the writer wrote logs before
    robots were recorded."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    old = tmp_path / "before_robots.mcap"
    with open(far_throw_path, "rb") as src, open(old, "wb") as dst:
        reader = make_reader(src)
        w = Writer(dst, compression=CompressionType.ZSTD)
        w.start(profile="", library="dmmp-throw")
        summary = reader.get_summary()
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data)
                      for sid, s in summary.schemas.items()}
        channel_ids = {cid: w.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
                       for cid, c in summary.channels.items()}
        for _, channel, message in reader.iter_messages():
            w.add_message(channel_ids[channel.id], log_time=message.log_time,
                          publish_time=message.publish_time, data=message.data)
        for record in reader.iter_metadata():
            if record.name != "robot":
                w.add_metadata(record.name, dict(record.metadata))
        w.finish()
    log, new = planlog.read_log(str(old)), planlog.read_log(far_throw_path)
    assert "robot" in new.metadata and "robot" not in log.metadata
    assert (log.robot, log.robot_fingerprint, log.joint_names) == ("panda", "", PANDA.joint_names)
    assert "before robots were recorded" in log.robot_note
    np.testing.assert_array_equal(log.q, new.q)
    np.testing.assert_array_equal(log.effort, new.effort)
