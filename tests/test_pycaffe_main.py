"""``python -m posenet_euler.pycaffe SCRIPT``: an unchanged pycaffe script (ours, written the way
caffe-posenet's create_posenet_lmdb_dataset.py, test_posenet.py and test_bayesian_posenet.py are)
runs with ``import caffe`` bound to posenet_euler.pycaffe."""
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

SCRIPTS = {
    'create.py': textwrap.dedent('''
    import sys
    sys.path.insert(0, "/nonexistent/caffe-posenet/python")   # as the scripts do; ignored
    import argparse, math
    import lmdb
    import numpy as np
    import caffe
    from caffe.io import datum_to_array
    import caffe.proto.caffe_pb2

    caffe.set_mode_gpu()
    rng = np.random.RandomState(0)

    # create_posenet_lmdb_dataset.py's way: uint8 images with 7 floats (xyz + wpqr) each
    env = lmdb.open("lmdb_test", map_size=1 << 24)
    for i in range(5):
        X = rng.randint(0, 256, (3, 12, 14)).astype(np.uint8)
        d = caffe.io.array_to_datum(X)
        d.float_data.extend(list(rng.randn(3)) + [1.0, 0.0, 0.0, 0.0])
        with env.begin(write=True) as txn:
            txn.put("{:0>10d}".format(i).encode(), d.SerializeToString())
    env.close()
    mean = caffe.io.array_to_blobproto(np.full((1, 3, 12, 14), 100.0))
    open("mean.binaryproto", "wb").write(mean.SerializeToString())
    caffe.Net("train.prototxt", caffe.TEST).save("w.caffemodel")
    print("Success!")
'''),
    'test.py': textwrap.dedent('''
    import sys
    sys.path.insert(0, "/nonexistent/caffe-posenet/python")   # as the scripts do; ignored
    import argparse, math
    import lmdb
    import numpy as np
    import caffe
    from caffe.io import datum_to_array
    import caffe.proto.caffe_pb2

    caffe.set_mode_gpu()
    rng = np.random.RandomState(0)

    # test_posenet.py's loop: a TEST net on its Data layer
    parser = argparse.ArgumentParser()
    parser.add_argument("--iter", type=int, required=True)
    args = parser.parse_args()
    poses = []
    for key, value in lmdb.open("lmdb_test", readonly=True).begin().cursor():
        d = caffe.proto.caffe_pb2.Datum()
        d.ParseFromString(value)
        poses.append(np.array(d.float_data))
    net = caffe.Net("train.prototxt", "w.caffemodel", caffe.TEST)
    results = np.zeros((args.iter, 2))
    for i in range(0, args.iter):
        net.forward()
        pose_q = np.squeeze(net.blobs["label_wpqr"].data)
        pose_x = np.squeeze(net.blobs["label_xyz"].data)
        predicted_q = np.squeeze(net.blobs["cls3_fc_wpqr"].data)
        predicted_x = np.squeeze(net.blobs["cls3_fc_xyz"].data)
        q1 = pose_q / np.linalg.norm(pose_q)
        q2 = predicted_q / np.linalg.norm(predicted_q)
        d = abs(np.sum(np.multiply(q1, q2)))
        theta = 2 * np.arccos(min(d, 1.0)) * 180 / math.pi
        results[i, :] = [np.linalg.norm(pose_x - predicted_x), theta]
        assert np.allclose(pose_x, poses[i % 5][:3], atol=1e-6), (pose_x, poses[i % 5])
        print("Iteration:  ", i, "  Error XYZ (m):  ", results[i, 0], "  Error Q (degrees):  ", theta)
    print("Median error ", np.median(results, axis=0)[0], "m  and ", np.median(results, axis=0)[1], "degrees.")
    print("Success!")
'''),
    'bayesian.py': textwrap.dedent('''
    import sys
    sys.path.insert(0, "/nonexistent/caffe-posenet/python")   # as the scripts do; ignored
    import argparse, math
    import lmdb
    import numpy as np
    import caffe
    from caffe.io import datum_to_array
    import caffe.proto.caffe_pb2

    caffe.set_mode_gpu()
    rng = np.random.RandomState(0)

    # test_bayesian_posenet.py's loop: datum_to_array, mean, random crops, forward_all
    net = caffe.Net("deploy.prototxt", "w.caffemodel", caffe.TEST)
    sample_size, sample_w, sample_h = net.blobs["data"].data.shape[0], net.blobs["data"].data.shape[2], net.blobs["data"].data.shape[3]
    blob_meanfile = caffe.proto.caffe_pb2.BlobProto()
    blob_meanfile.ParseFromString(open("mean.binaryproto", "rb").read())
    meanfile = np.squeeze(np.array(caffe.io.blobproto_to_array(blob_meanfile)))
    env = lmdb.open("lmdb_test")
    datum = caffe.proto.caffe_pb2.Datum()
    count = 0
    for key, value in env.begin().cursor():
        datum.ParseFromString(value)
        label = np.array(datum.float_data)
        data = datum_to_array(datum) - meanfile
        batch = np.zeros((sample_size, 3, sample_w, sample_h))
        for i in range(sample_size):
            x, y = rng.randint(0, data.shape[1] - sample_w + 1), rng.randint(0, data.shape[2] - sample_h + 1)
            batch[i] = data[:, x:x + sample_w, y:y + sample_h]
        net.forward_all(data=batch)
        predicted_x = np.squeeze(net.blobs["cls3_fc_xyz"].data)
        assert predicted_x.shape == (sample_size, 3)
        covariance_x = np.cov(predicted_x, rowvar=0)
        uncertainty_x = covariance_x[0, 0] + covariance_x[1, 1] + covariance_x[2, 2]
        assert uncertainty_x > 0, "MC dropout: the samples differ"
        count += 1
    print("Frames:", count, "uncertainty", uncertainty_x)
    print("Success!")
'''),
}

HEAD = """name: "tiny_posenet"
{data}
layer {{ name: "conv" type: "Convolution" bottom: "data" top: "conv"
        convolution_param {{ num_output: 4 kernel_size: 3 weight_filler {{ type: "gaussian" std: 0.05 }} }} }}
layer {{ name: "relu" type: "ReLU" bottom: "conv" top: "conv" }}
layer {{ name: "drop" type: "Dropout" bottom: "conv" top: "conv"
        dropout_param {{ dropout_ratio: 0.5 sample_weights_test: true }} }}
layer {{ name: "cls3_fc_pose_xyz" type: "InnerProduct" bottom: "conv" top: "cls3_fc_xyz"
        inner_product_param {{ num_output: 3 weight_filler {{ type: "gaussian" std: 0.05 }} }} }}
layer {{ name: "cls3_fc_pose_wpqr" type: "InnerProduct" bottom: "conv" top: "cls3_fc_wpqr"
        inner_product_param {{ num_output: 4 weight_filler {{ type: "gaussian" std: 0.05 }} }} }}
"""
TRAIN_DATA = """layer { name: "data" type: "Data" top: "data" top: "label"
  data_param { source: "lmdb_test" batch_size: 1 backend: LMDB }
  transform_param { crop_size: 10 mean_file: "mean.binaryproto" } }
layer { name: "slice_label" type: "Slice" bottom: "label" top: "label_xyz" top: "label_wpqr"
  slice_param { slice_dim: 1 slice_point: 3 } }"""
DEPLOY_DATA = 'input: "data" input_shape { dim: 6 dim: 3 dim: 10 dim: 10 }'


def test_pycaffe_scripts_run_to_success(tmp_path):
    for name, code in SCRIPTS.items():
        (tmp_path / name).write_text(code)
    (tmp_path / "train.prototxt").write_text(HEAD.format(data=TRAIN_DATA))
    (tmp_path / "deploy.prototxt").write_text(HEAD.format(data=DEPLOY_DATA))
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = {}
    for name, args in (("create.py", []), ("test.py", ["--iter", "7"]), ("bayesian.py", [])):
        r = subprocess.run([sys.executable, "-m", "posenet_euler.pycaffe", name, *args],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, f"{name}: {r.stderr[-3000:]}"
        assert r.stdout.splitlines()[-1] == "Success!" and "set_mode_gpu" in r.stderr
        out[name] = r.stdout
    assert sum(l.startswith("Iteration:") for l in out["test.py"].splitlines()) == 7
    assert "Frames: 5" in out["bayesian.py"]


def test_usage_a_missing_script_and_exit_codes(tmp_path, capsys, monkeypatch):
    from posenet_euler.pycaffe.__main__ import main
    assert main([]) == 2 and "usage:" in capsys.readouterr().err
    assert main([str(tmp_path / "nope.py")]) == 2
    assert "nope.py: no such script" in capsys.readouterr().err
    (tmp_path / "m_exit.py").write_text("import caffe, sys\nprint(caffe.TEST)\nsys.exit(3)\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", list(sys.argv))
    monkeypatch.setattr(sys, "path", list(sys.path))
    with pytest.raises(SystemExit) as ei:
        main(["-m", "m_exit"])
    assert ei.value.code == 3
    assert capsys.readouterr().out == "1\n"
    for name in ("caffe", "caffe.io", "caffe.proto", "caffe.proto.caffe_pb2"):
        monkeypatch.delitem(sys.modules, name, raising=False)
