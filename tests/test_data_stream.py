"""Impulse rows that need not fit in memory (issue 18 part 2): the bounded row store, the lazy
EXR reader and its decode pool, the packed copy (``torchsss pack``) and fits that stream.

References come from outside the code under test: the rows are rebuilt here from the EXR files
with ``read_exr`` and plain indexing, the way the dense load always read them; a fit on streamed
or packed rows is compared with the same fit on dense rows."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from torchsss import fit as F
from torchsss.cli import main
from torchsss.data.dataset import ImpulseDataset
from torchsss.data.packed import PackError, open_packed, pack_dataset
from torchsss.data.stream import RowField, RowStore, row_nbytes
from torchsss.fit.config import ImpulsesConfig
from torchsss.io.exr import read_exr

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))

from test_fit import small_config, truth_model, write_dataset  # noqa: E402

STREAM = {"load": "stream", "memory_mb": 0.0084, "decode": "thread", "workers": 2}  # 3 rows


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A tiny dataset (12 impulses, 225 valid texels, truth) and the model over its atlas."""
    root = tmp_path_factory.mktemp("stream")
    truth, _ = truth_model(small_config())
    write_dataset(root / "data", truth, list(range(0, truth.n_texels, 19)))
    return root, truth.valid_index.clone()


def reference_rows(root: Path, valid_index) -> dict:
    """Every impulse's rows straight from its EXR files: valid texels, divided by the flux."""
    man = json.loads((root / "manifest.json").read_text())
    vi = torch.as_tensor(valid_index)
    out = {k: [] for k in ("response", "sigma", "mask", "truth")}
    for e in man["impulses"]:
        img = read_exr(root / e["file"], ["response", "mask", "sigma"]).data
        t = read_exr(root / e["truth"], ["response"]).data[0]
        f = float(e["flux"])
        m = img[1].reshape(-1)[vi] > 0.5
        r = img[0].reshape(-1)[vi] / f
        # the format: unobserved texels read 0 unless the impulse is censored
        out["response"].append(r if e.get("censored", False) else torch.where(m, r, 0.0))
        out["mask"].append(m)
        out["sigma"].append(img[2].reshape(-1)[vi] / f)
        out["truth"].append(t.reshape(-1)[vi] / f)
    return {k: torch.stack(v) for k, v in out.items()}


def one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def fit_toml(path: Path, extra: str = "") -> Path:
    path.write_text('seed = 3\nthreads = 1\ncheckpoint_every = 4\neval_every = 3\n'
                    'dtype = "float64"\nholdout_fraction = 0.25\n'
                    '[model]\nsigma_a = [0.05]\nsigma_s_prime = [1.0]\neta = 1.3\n'
                    'kernel_size = 5\n[optim]\nsteps = 8\nbatch_size = 4\ninit_steps = 4\n'
                    'warmup_steps = 2\nselect_every = 3\n' + extra)
    return path


class TestRows:
    def test_every_reader_gives_the_reference_rows(self, made, tmp_path):
        """Dense load, streamed EXRs (threads and processes), a pack read densely and streamed:
        the same bits as the EXR files give."""
        root, vi = made
        ref = reference_rows(root / "data", vi)
        ds = ImpulseDataset(root / "data")
        s = pack_dataset(root / "data", tmp_path / "p", shard_rows=5, kind="thread", workers=2)
        assert (s["impulses"], s["shards"], s["written"], s["truth"]) == (12, 3, 3, True)
        readers = {
            "dense": F.load_impulses(ds, vi),
            "exr threads": F.load_impulses(ds, vi, config=ImpulsesConfig(**STREAM)),
            "exr processes": F.load_impulses(ds, vi, config=ImpulsesConfig(
                **{**STREAM, "decode": "process"})),
            "packed": F.load_impulses(ds, vi, packed=tmp_path / "p"),
            "packed stream": F.load_impulses(ds, vi, packed=tmp_path / "p",
                                             config=ImpulsesConfig(**STREAM)),
        }
        order = torch.tensor([11, 0, 5, 4, 5, 10, 3, 2, 1, 9, 8, 7, 6])  # across shards, twice
        for name, d in readers.items():
            assert d.streamed == ("stream" in name or "exr" in name), name
            for f in ref:
                assert torch.equal(getattr(d, f)[order], ref[f][order]), (name, f)
                assert getattr(d, f).dtype == ref[f].dtype
            assert torch.equal(d.observed_any(), ref["mask"].any(0)), name
        # every shard file opens as np.load(mmap_mode="r") and holds the rows in manifest order
        resp = np.load(tmp_path / "p/shards/000001.response.npy", mmap_mode="r")
        assert np.array_equal(resp, ref["response"][5:10].numpy())
        bits = np.load(tmp_path / "p/shards/000002.mask.npy", mmap_mode="r")
        assert np.array_equal(np.unpackbits(bits, axis=1, count=vi.numel()).astype(bool),
                              ref["mask"][10:].numpy())
        for d in readers.values():
            if d.streamed:
                d.response.store.close()

    def test_float16_sigma_error_is_measured(self, made, tmp_path):
        """float16 sigma keeps 2^-11 relative precision even where a row's sigma spans 8
        decades (float16 alone underflows below 6e-8 relative)."""
        from torchsss.io.exr import write_exr

        root, vi = made
        data = tmp_path / "data"
        shutil.copytree(root / "data", data)
        e = json.loads((data / "manifest.json").read_text())["impulses"][0]
        img = read_exr(data / e["file"], ["response", "mask", "sigma"]).data.numpy()
        img[2] *= np.logspace(-8, 0, img[2].size, dtype=np.float32).reshape(img[2].shape)
        write_exr(data / e["file"], img, ["response", "mask", "sigma"])
        ref = reference_rows(data, vi)
        s = pack_dataset(data, tmp_path / "p16", sigma="float16", kind="thread", workers=1)
        d = F.load_impulses(ImpulseDataset(data), vi, packed=tmp_path / "p16")
        m = ref["mask"]
        rel = ((d.sigma - ref["sigma"]).abs() / ref["sigma"])[m]
        assert float(rel.max()) == pytest.approx(s["sigma_max_rel_error"], rel=1e-6)
        # float16's half ulp (2^-11) plus the float32 scaling's rounding: no underflow
        assert 0 < s["sigma_max_rel_error"] <= 2.0**-11 * (1 + 1e-3)
        assert torch.equal(d.response, ref["response"]) and torch.equal(d.mask, m)
        s32 = pack_dataset(data, tmp_path / "p32", kind="thread", workers=1)
        assert s32["sigma_max_rel_error"] == 0.0
        per_texel = 12 * vi.numel()
        assert s32["bytes"] - s["bytes"] == pytest.approx(2 * per_texel - 4 * 12, abs=200)

    def test_field_indexing(self, made):
        root, vi = made
        ds = ImpulseDataset(root / "data")
        dense = F.load_impulses(ds, vi)
        st = F.load_impulses(ds, vi, config=ImpulsesConfig(**{**STREAM, "workers": 1}))
        r = st.response
        assert isinstance(r, RowField) and r.shape == dense.response.shape and len(r) == 12
        assert torch.equal(r[-1], dense.response[-1]) and r[3].shape == (vi.numel(),)
        assert torch.equal(r[2:9:3], dense.response[2:9:3])
        keep = torch.zeros(12, dtype=torch.bool)
        keep[[1, 7]] = True
        assert torch.equal(st.mask[keep], dense.mask[keep])
        assert torch.equal(st.truth[np.array([4, 4])], dense.truth[[4, 4]])
        sub = st.subset([9, 2, 6])
        assert sub.streamed and torch.equal(sub.sigma[[2, 0]], dense.sigma[[6, 9]])
        assert torch.equal(sub.observed_any(), dense.mask[[9, 2, 6]].any(0))
        with pytest.raises(IndexError, match=r"index 12 is out of range for 12 rows"):
            r[[0, 12]]
        with pytest.raises(TypeError, match=r"rows are indexed by an int, a slice"):
            r[0.5]
        with pytest.raises(ValueError, match=r"sigma must be a field of the same row store"):
            F.ImpulseData(st.ids, st.texel, st.channel, st.flux, st.response,
                          dense.sigma, st.mask)


def test_a_dead_decode_worker_is_one_error(made):
    import multiprocessing as mp
    import os
    import signal

    from torchsss.data.stream import DecodeError, DecodePool

    root, vi = made
    ds = ImpulseDataset(root / "data")
    ents = ds.entries
    # this process may hold other children (another test's pool in the same xdist worker):
    # kill one that this pool started
    before = {c.pid for c in mp.active_children()}
    pool = DecodePool(ds.root, ds.texture_size, vi.numpy(), kind="process", workers=2)
    assert len(pool.map(ents[:4])) == 4
    mine = [c for c in mp.active_children() if c.pid not in before]
    assert mine, "the pool must have started worker processes"
    os.kill(mine[0].pid, signal.SIGKILL)
    mine[0].join(timeout=10)
    with pytest.raises(DecodeError, match=r"DecodePool.map\(\): a decode worker process died"):
        pool.map(ents)
    pool.close()


class CountingSource:
    """A row source whose reads the test counts: row ``k`` of field f is ``k`` everywhere."""

    def __init__(self, n=10, width=7):
        self.n, self.width, self.fields, self.reads = n, width, ("response", "sigma", "mask"), []

    def read(self, rows, fields=None):
        rows = [int(r) for r in rows]
        self.reads.append(rows)
        v = torch.tensor(rows, dtype=torch.float32)[:, None].expand(-1, self.width)
        return {"response": v.clone(), "sigma": v + 1, "mask": v > 4}


class TestBound:
    def test_the_store_holds_at_most_its_bound(self):
        """Which reads reach the source shows what the store holds: least recently used out."""
        src = CountingSource()
        st = RowStore(src, 3)
        ask = lambda *rows: st.rows(torch.tensor(rows))  # noqa: E731
        assert torch.equal(ask(0, 1, 2)["sigma"][:, 0], torch.tensor([1.0, 2.0, 3.0]))
        ask(2, 0, 1)
        assert src.reads == [[0, 1, 2]]  # all three held
        ask(3)  # evicts 2 (least recently used: 2, then 0, then 1 were asked for)
        ask(0, 1)
        assert src.reads == [[0, 1, 2], [3]]
        ask(2)
        assert src.reads[-1] == [2]  # was evicted
        got = ask(9, 8, 7, 6, 5, 9)  # more than the bound in one request: answered whole
        assert got["response"][:, 0].tolist() == [9, 8, 7, 6, 5, 9]
        assert st.rows_held == 3 and st.peak_rows_held == 3
        # the held rows are copies of their own, not views pinning the 5-row block read
        assert st.held_nbytes() == 3 * 7 * (4 + 4 + 1)

    def test_a_streamed_fit_stays_within_the_bound(self, made, tmp_path):
        root, vi = made
        cfg = F.load_config(fit_toml(tmp_path / "FIT.toml"))
        ds = ImpulseDataset(root / "data")
        data = F.load_impulses(ds, vi, config=ImpulsesConfig(**{**STREAM, "workers": 1}))
        store = data.response.store
        model, _ = F.build_model(ds.atlas, cfg, 1)
        seen = []
        F.fit(model, data, cfg, progress=False,
              callback=lambda *a: seen.append((store.rows_held, store.held_nbytes())))
        per_row = row_nbytes(vi.numel(), True)
        assert store.max_rows == int(0.0084 * 2**20 // per_row) == 3
        assert store.peak_rows_held <= 3 and all(n <= 3 and b <= 3 * per_row for n, b in seen)
        assert store.rows_read > 12  # rows were read again and again, never all held


    def test_each_rank_reads_only_its_shard(self, made, tmp_path):
        """Under torchrun a rank's step reads its share of the batch and nothing else."""
        from torchsss.fit.distributed import Ranks
        from torchsss.fit.loop import _sharded_data_loss

        root, vi = made
        cfg = F.load_config(fit_toml(tmp_path / "FIT.toml"))
        ds = ImpulseDataset(root / "data")
        data = F.load_impulses(ds, vi, config=ImpulsesConfig(**{**STREAM, "workers": 1}))
        src = data.response.store.source
        read, seen = src.read, []
        src.read = lambda rows, fields=None: (seen.extend(int(r) for r in rows),
                                              read(rows, fields))[1]
        model, _ = F.build_model(ds.atlas, cfg, 1)
        sel = torch.tensor([7, 2, 9, 4, 11])
        for rank in (0, 1):
            seen.clear()
            _sharded_data_loss(model, data, sel, cfg, Ranks(rank, 2), torch.device("cpu"))
            assert sorted(seen) == sorted(sel[rank::2].tolist())


class TestFit:
    def test_streamed_and_packed_fits_equal_the_dense_fit(self, made, tmp_path):
        """float64: the same loss history, held-out split and errors, step for step; a dense
        fit killed at step 4 resumes on packed, streamed rows to the same result."""
        root, vi = made
        base = F.load_config(fit_toml(tmp_path / "FIT.toml"))
        pack_dataset(root / "data", tmp_path / "p", shard_rows=5, kind="thread", workers=1)
        a = F.fit_dataset(root / "data", tmp_path / "a.pt", base, progress=False)
        assert not a.data.streamed and a.history["validation_step"] == [0, 3, 6, 8]
        cfg = F.load_config(fit_toml(tmp_path / "S.toml", "[impulses]\nload = \"stream\"\n"
                                     "memory_mb = 0.0084\ndecode = \"thread\"\nworkers = 1\n"))
        b = F.fit_dataset(root / "data", tmp_path / "b.pt", cfg, progress=False,
                          packed=tmp_path / "p")
        assert b.data.streamed and b.data.response.store.peak_rows_held <= 3
        assert b.history == a.history and (b.train, b.holdout) == (a.train, a.holdout)
        assert b.holdout_eval == a.holdout_eval
        # the report streams too: its training errors are the dense data's
        from torchsss.fit.report import write_report

        doc = write_report(b, b.data, tmp_path / "rb", dataset=b.dataset)
        dense = F.evaluate(a.model, a.data, a.train)
        assert [e["rel_l2_truth"] for e in doc["per_impulse"] if e["split"] == "train"] == \
            dense["rel_l2_truth"]
        assert (tmp_path / "rb" / "holdout_hits.png").is_file()
        assert b.data.response.store.peak_rows_held <= 3

        class Killed(Exception):
            pass

        def kill(step, model, history):
            if step == 5:
                raise Killed

        with pytest.raises(Killed):
            F.fit_dataset(root / "data", tmp_path / "c.pt", base, progress=False, callback=kill)
        c = F.fit_dataset(root / "data", tmp_path / "c.pt", cfg, resume=True, progress=False,
                          packed=tmp_path / "p")
        assert c.history == a.history
        sa, sc = a.model.state_dict(), c.model.state_dict()
        assert all(torch.equal(sa[k], sc[k]) for k in sa)

    def test_evaluation_streams(self, made, tmp_path):
        root, vi = made
        ds = ImpulseDataset(root / "data")
        dense = F.load_impulses(ds, vi)
        st = F.load_impulses(ds, vi, config=ImpulsesConfig(**{**STREAM, "workers": 1}))
        model, _ = F.build_model(ds.atlas, small_config(), 1)
        want = F.evaluate(model, dense, list(range(12)), chunk=100)
        assert F.evaluate(model, st, list(range(12)), chunk=5) == want
        assert st.response.store.peak_rows_held <= 3


class TestConfig:
    def test_impulses_table(self, tmp_path):
        cfg = F.load_config(overrides={"impulses": {"load": "stream", "memory_mb": 512,
                                                    "decode": "thread", "workers": 3}})
        assert F.FitConfig.from_dict(cfg.to_dict()) == cfg
        assert cfg.impulses == ImpulsesConfig("stream", 512.0, "thread", 3)
        for d, msg in (({"load": "lazy"}, r"impulses.load must be one of \['auto', 'memory'"),
                       ({"memory_mb": 0}, r"impulses.memory_mb must be a finite number > 0"),
                       ({"decode": "fork"}, r"impulses.decode must be one of"),
                       ({"workers": -1}, r"impulses.workers must be >= 0"),
                       ({"cache": 1}, r"unknown key 'impulses.cache'")):
            with pytest.raises(F.FitConfigError, match=msg):
                F.load_config(overrides={"impulses": d})


class TestPack:
    def test_a_killed_pack_resumes(self, made, tmp_path, capsys):
        root, _ = made
        whole = tmp_path / "whole"
        pack_dataset(root / "data", whole, shard_rows=4, kind="thread", workers=1)

        class Killed(Exception):
            pass

        def stop(k):
            if k == 1:
                raise Killed

        out = tmp_path / "out"
        with pytest.raises(Killed):
            pack_dataset(root / "data", out, shard_rows=4, kind="thread", workers=1,
                         on_shard=stop)
        assert not json.loads((out / "packed.json").read_text())["complete"]
        done = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns)
                for p in (out / "shards").iterdir() if p.name[:6] in ("000000", "000001")}
        assert len(done) == 10  # 2 shards x (response, sigma, mask, truth, .json)
        (out / "shards" / ".000002.response.npy.x.tmp.npy").write_bytes(b"half")  # a kill -9's
        with pytest.raises(PackError, match=r"is an unfinished pack: run torchsss pack"):
            open_packed(out, ImpulseDataset(root / "data"), made[1])
        args = ["pack", str(root / "data"), str(out), "--shard-rows", "4", "--decode", "thread",
                "--quiet", "--json"]
        assert main(args) == 0
        s = json.loads(capsys.readouterr().out)
        assert (s["written"], s["kept"]) == (1, 2)
        assert {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in (out / "shards")
                .iterdir() if p.name in done} == done  # finished shards never rewritten
        files = sorted(p.relative_to(whole) for p in whole.rglob("*") if p.is_file())
        assert files == sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
        for f in files:
            if f.suffix == ".npy":
                assert (whole / f).read_bytes() == (out / f).read_bytes(), f
        assert main(args) == 2  # complete: refused
        assert "is a complete pack already; pass --overwrite" in one_line(capsys)
        assert main([*args, "--overwrite"]) == 0
        assert json.loads(capsys.readouterr().out)["written"] == 3

    def test_bad_input_is_one_line(self, made, tmp_path, capsys):
        root, _ = made
        other = tmp_path / "other"
        shutil.copytree(root / "data", other)
        man = json.loads((other / "manifest.json").read_text())
        last = man["impulses"].pop()
        (other / last["file"]).unlink()
        (other / last["truth"]).unlink()
        (other / "manifest.json").write_text(json.dumps(man))
        pack = tmp_path / "p"
        assert main(["pack", str(root / "data"), str(pack), "--shard-rows", "5",
                     "--decode", "thread", "--quiet"]) == 0
        capsys.readouterr()
        toml = fit_toml(tmp_path / "FIT.toml")

        def fit(data, packed):
            return main(["fit", "--data", str(data), "--out", str(tmp_path / "m.pt"),
                         "--config", str(toml), "--packed", str(packed), "--quiet",
                         "--no-report"])

        assert fit(other, pack) == 2
        err = one_line(capsys)
        assert f"{str(pack)!r} must be a pack of {str(other)!r}; it is a pack of another " \
               "dataset" in err and err.startswith("torchsss fit: error: open_packed(): ")
        assert fit(root / "data", tmp_path) == 2
        assert "--packed must be a packed copy made by torchsss pack" in one_line(capsys)
        shard = pack / "shards" / "000001.sigma.npy"
        with open(shard, "r+b") as fh:
            fh.truncate(shard.stat().st_size - 8)
        assert fit(root / "data", pack) == 2
        err = one_line(capsys)
        assert f"{str(shard)!r} is truncated or damaged" in err
        assert not (tmp_path / "m.pt").exists()
        # an unfinished pack of another dataset is not resumed over
        assert main(["pack", str(other), str(pack), "--decode", "thread", "--quiet"]) == 2
        assert "is a complete pack already" in one_line(capsys)
        doc = json.loads((pack / "packed.json").read_text())
        (pack / "packed.json").write_text(json.dumps({**doc, "complete": False}))
        assert main(["pack", str(other), str(pack), "--decode", "thread", "--quiet"]) == 2
        assert "holds an unfinished pack of another dataset; pass --overwrite" in one_line(
            capsys)
        assert fit(root / "data", pack) == 2
        assert "is an unfinished pack: run torchsss pack" in one_line(capsys)
        with pytest.raises(PackError, match=r"must be a packed copy made by torchsss pack"):
            open_packed(tmp_path, ImpulseDataset(root / "data"), made[1])
