#!/usr/bin/env python3
"""Hostile-but-realistic inputs to the `wtao` binary, by class, each judged clean or not: classes
1-6 of issue 12 (bad input), S1-S8 of issue 24 (a shared lab machine: security).

    python3 bench/hostile.py [path/to/wtao] [--class=N ...]   # default: target/release/wtao
    python3 bench/hostile.py target/release/wtao --class=S1 --class=S2   # issue 24's display, names

A case is clean when wtao does what the class asks: a refusal exits 2 with one `error:` line that
names the flag or key (and no panic); an output case leaves links, devices and the previous report
as they were; a warning case warns. Prints one line per case and a table of clean cases per class.
Runs as any user; the device cases need root (mknod) and are skipped otherwise.
"""
import json, os, shutil, signal, stat, subprocess, sys, tempfile, time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARGS = [a for a in sys.argv[1:] if not a.startswith("--class=")]
ONLY = {a.split("=")[1] for a in sys.argv[1:] if a.startswith("--class=")}
WTAO = os.path.abspath(ARGS[0]) if ARGS else os.path.join(ROOT, "target/release/wtao")
SMALL = os.path.join(ROOT, "crates/wtao-cli/tests/data/small.toml")
TMP = tempfile.mkdtemp(prefix="wtao-hostile-")
CASES = []


def case(cls, name):
    def wrap(f):
        CASES.append((cls, name, f))
        return f
    return wrap


def run(*args, timeout=120, **kw):
    try:
        p = subprocess.run([WTAO, *args], capture_output=True, text=True, timeout=timeout, cwd=TMP, **kw)
        return p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired:
        return "timeout", "", ""


def refused(r, *names):
    rc, out, err = r
    return (rc == 2 and "panicked" not in err and err.count("error:") == 1
            and all(n in err for n in names))


def fresh(name):
    d = os.path.join(TMP, name)
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    return d


def toml_with(*pairs):
    text = open(SMALL).read()
    for old, new in pairs:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = os.path.join(TMP, f"cfg{len(os.listdir(TMP))}.toml")
    open(path, "w").write(text)
    return path


STEP = ["step-response", "--frames", "20"]
LIVE = ["--wfs", "hostile-wfs", "--tweeter", "hostile-t", "--woofer", "hostile-w", "--frames", "1",
        "--timeout-ms", "10", "--name", "hostile"]

# 1. Output paths: links, devices, FIFOs and unwritable folders.
@case(1, "--csv through a symlink to a file keeps the link")
def _():
    d = fresh("link")
    open(f"{d}/real.csv", "w").write("old")
    os.symlink("real.csv", f"{d}/link.csv")
    rc, _, _ = run(*STEP, "--csv", f"{d}/link.csv")
    return rc == 0 and os.path.islink(f"{d}/link.csv") and open(f"{d}/real.csv").read().startswith("k,")

@case(1, "--plot through a symlink keeps the link")
def _():
    d = fresh("plotlink")
    os.symlink("real.png", f"{d}/p.png")
    rc, _, _ = run(*STEP, "--csv", f"{d}/a.csv", "--plot", f"{d}/p.png")
    return rc == 0 and os.path.islink(f"{d}/p.png") and os.path.getsize(f"{d}/real.png") > 0

@case(1, "phase-screen --out through a symlink keeps the link")
def _():
    d = fresh("fitslink")
    os.symlink("real.fits", f"{d}/s.fits")
    rc, _, _ = run("phase-screen", "--size", "32", "--pixel-scale", "0.05", "--r0", "0.1", "--out", f"{d}/s.fits")
    return rc == 0 and os.path.islink(f"{d}/s.fits") and os.path.getsize(f"{d}/real.fits") > 0

@case(1, "--csv to a link to /dev/null leaves /dev/null a device")
def _():
    d = fresh("null")
    os.symlink("/dev/null", f"{d}/null")
    rc, _, _ = run(*STEP, "--csv", f"{d}/null")
    return rc == 0 and os.path.islink(f"{d}/null") and stat.S_ISCHR(os.stat("/dev/null").st_mode)

def device(d):
    if os.geteuid() != 0:
        return None
    os.mknod(f"{d}/dev", 0o666 | stat.S_IFCHR, os.makedev(1, 3))  # a private /dev/null
    return f"{d}/dev"

@case(1, "--csv to a character device writes through it")
def _():
    d = fresh("chr")
    dev = device(d)
    if dev is None:
        return "skip"
    rc, _, _ = run(*STEP, "--csv", dev)
    return rc == 0 and stat.S_ISCHR(os.lstat(dev).st_mode)

@case(1, "phase-screen --out to a character device writes through it")
def _():
    d = fresh("chr2")
    dev = device(d)
    if dev is None:
        return "skip"
    rc, _, _ = run("phase-screen", "--size", "32", "--pixel-scale", "0.05", "--r0", "0.1", "--out", dev)
    return rc == 0 and stat.S_ISCHR(os.lstat(dev).st_mode)

@case(1, "--csv to a FIFO with a reader stays a FIFO and delivers")
def _():
    d = fresh("fifo")
    os.mkfifo(f"{d}/f")
    reader = subprocess.Popen(["cat", f"{d}/f"], stdout=subprocess.PIPE, text=True)
    rc, _, _ = run(*STEP, "--csv", f"{d}/f")
    got = reader.communicate(timeout=30)[0]
    return rc == 0 and stat.S_ISFIFO(os.lstat(f"{d}/f").st_mode) and got.startswith("k,")

@case(1, "--csv through a dangling symlink creates its target")
def _():
    d = fresh("dangle")
    os.symlink("made.csv", f"{d}/l.csv")
    rc, _, _ = run(*STEP, "--csv", f"{d}/l.csv")
    return rc == 0 and os.path.islink(f"{d}/l.csv") and os.path.exists(f"{d}/made.csv")

@case(1, "--csv in a folder that takes no files is refused before work")
def _():
    return refused(run(*STEP, "--csv", "/proc/wtao.csv"), "--csv")

@case(1, "--plot in a folder that takes no files is refused before work")
def _():
    d = fresh("plotproc")
    r = run(*STEP, "--csv", f"{d}/a.csv", "--plot", "/proc/wtao.png")
    return refused(r, "--plot") and not os.path.exists(f"{d}/a.csv")

@case(1, "simulate --out under /proc is refused before work")
def _():
    return refused(run("simulate", "--config", SMALL, "--frames", "50", "--out", "/proc/wtao-report"), "--out")

@case(1, "design --out to a folder is refused")
def _():
    return refused(run("design", "--config", SMALL, "--out", TMP), "--out")

@case(1, "--csv to a socket is refused")
def _():
    import socket
    d = fresh("sock")
    s = socket.socket(socket.AF_UNIX)
    s.bind(f"{d}/s")
    r = run(*STEP, "--csv", f"{d}/s")
    s.close()
    return refused(r, "--csv")

# 2. The report folder: whole or not at all.
def report(d, *extra, **kw):
    return run("simulate", "--config", SMALL, "--frames", "300", "--out", d, *extra, **kw)

def snapshot(d):
    return {f: open(os.path.join(d, f), "rb").read() for f in sorted(os.listdir(d))}

@case(2, "a second run replaces the report whole (no file of the first left)")
def _():
    d = os.path.join(fresh("rep1"), "r")
    report(d)
    open(f"{d}/extra.png", "w").write("")
    rc, _, _ = report(d, "--seed", "2")
    return rc == 0 and not os.path.exists(f"{d}/extra.png")

@case(2, "Ctrl-C before statistics leaves the previous report intact, no hidden files")
def _():
    base = fresh("rep2")
    d = os.path.join(base, "r")
    report(d)
    before = snapshot(d)
    # shaneao's design takes seconds: the signal comes before the first frame.
    p = subprocess.Popen([WTAO, "simulate", "--preset", "shaneao", "--frames", "100000", "--out", d],
                         stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=600)
    return snapshot(d) == before and os.listdir(base) == ["r"]

@case(2, "Ctrl-C after statistics writes a report that says interrupted")
def _():
    base = fresh("rep3")
    d = os.path.join(base, "r")
    p = subprocess.Popen([WTAO, "simulate", "--config", SMALL, "--frames", "1000000", "--out", d],
                         stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    time.sleep(8)
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=60)
    try:
        s = json.load(open(f"{d}/summary.json"))
    except Exception:
        return False
    return s.get("interrupted") is True and os.listdir(base) == ["r"]

@case(2, "a full disk mid-report leaves the previous report intact")
def _():
    if os.geteuid() != 0:
        return "skip"
    base = fresh("rep4")
    mnt = os.path.join(base, "small")
    os.makedirs(mnt)
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", mnt]).returncode != 0:
        return "skip"
    try:
        d = os.path.join(mnt, "r")
        rc, _, _ = report(d)
        if rc != 0:
            return "skip"
        before = snapshot(d)
        # The telemetry fits, the rest of the report does not (or the run is refused up front).
        rc, _, err = run("simulate", "--config", SMALL, "--frames", "1100", "--out", d)
        return rc in (1, 2) and snapshot(d) == before and os.listdir(mnt) == ["r"]
    finally:
        subprocess.run(["umount", mnt])

@case(2, "--out at a folder of other files is refused, nothing deleted")
def _():
    d = fresh("rep5")
    open(f"{d}/thesis.tex", "w").write("keep")
    r = report(d)
    return refused(r, "--out") and open(f"{d}/thesis.tex").read() == "keep"

@case(2, "--frames shorter than the settling window says so")
def _():
    rc, out, err = run("simulate", "--preset", "shaneao", "--frames", "300", "--out", fresh("rep6") + "/r")
    return rc == 0 and "settle" in err

# 3. Flags that must not be ignored, numbers that must not mislead.
@case(3, "stability --preset shaneao --gain 3 applies the gain")
def _():
    rc, out, err = run("stability", "--preset", "shaneao-8x", "--gain", "3", "--json", timeout=600)
    try:
        v = json.loads(out)
    except Exception:
        return False
    return rc == 0 and "3" in json.dumps(v) and v.get("stable") is False

@case(3, "transfer on an unstable loop warns and gives no bandwidth")
def _():
    rc, out, err = run("transfer", "--gain", "3.5", "--csv", f"{TMP}/t.csv")
    return rc == 0 and "unstable" in err and "rejection bandwidth: none" in out

@case(3, "a design with more modes than slopes is refused naming the key")
def _():
    cfg = toml_with()
    open(cfg, "a").write("\n[modes.tweeter]\ncount = 140\n")
    return refused(run("design", "--config", cfg, "--out", f"{TMP}/d.fits"), "modes.tweeter.count")

# 4. Unbounded sizes.
@case(4, "step-response --frames 10^15")
def _():
    return refused(run("step-response", "--frames", "1000000000000000", "--csv", f"{TMP}/s.csv", timeout=30), "--frames")

@case(4, "transfer --points 10^12")
def _():
    return refused(run("transfer", "--points", "1000000000000", "--csv", f"{TMP}/t.csv", timeout=30), "--points")

@case(4, "stability-map 10^5 × 10^5")
def _():
    return refused(run("stability-map", "--x", "gain:0:1:100000", "--y", "alpha:0:0.9:100000", "--csv", f"{TMP}/m.csv", timeout=30), "--x")

@case(4, "stability-map 2000 × 2000 grid")
def _():
    return refused(run("stability-map", "--x", "gain:0:1:2000", "--y", "alpha:0:0.9:2000", "--csv", f"{TMP}/m.csv", timeout=30), "--x")

@case(4, "modes --count 100000 refused at once")
def _():
    return refused(run("modes", "--basis", "natural", "--mirror", "woofer", "--config", SMALL, "--count", "100000", "--out", f"{TMP}/m.fits", timeout=30), "--count")

@case(4, "modes --count 10^19 (overflow)")
def _():
    return refused(run("modes", "--basis", "kl", "--mirror", "tweeter", "--config", SMALL, "--count", "10000000000000000000", "--out", f"{TMP}/m.fits", timeout=30), "--count")

@case(4, "a 2 GB config file is refused before reading")
def _():
    p = os.path.join(TMP, "big.toml")
    with open(p, "wb") as f:
        f.truncate(2 << 30)
    r = run("stability", "--config", p, timeout=30)
    os.remove(p)
    return refused(r, "big.toml")

@case(4, "simulate --frames 10^12 refused up front")
def _():
    return refused(run("simulate", "--config", SMALL, "--frames", "1000000000000", "--out", fresh("big") + "/r", timeout=60), "frames")

# 5. Non-finite results from finite inputs.
@case(5, "simulate --r0 1e-300")
def _():
    r = run("simulate", "--config", SMALL, "--frames", "200", "--r0", "1e-300", "--json", "--out", fresh("nf1") + "/r")
    return refused(r, "r0")

@case(5, "simulate --wind 1e300")
def _():
    r = run("simulate", "--config", SMALL, "--frames", "200", "--wind", "1e300", "--json", "--out", fresh("nf2") + "/r")
    return refused(r, "wind")

@case(5, "sensor.slope_noise_rad = 1e300")
def _():
    cfg = toml_with(("[sensor]\n", "[sensor]\nslope_noise_rad = 1e300\n"))
    return refused(run("simulate", "--config", cfg, "--frames", "200", "--out", fresh("nf3") + "/r"), "slope_noise_rad")

@case(5, "lenslets pixel scale 1e-30 arcsec")
def _():
    cfg = toml_with(("[sensor]\n", "[sensor]\n[sensor.lenslets]\npixel_scale_arcsec = 1e-30\n"))
    return refused(run("simulate", "--config", cfg, "--frames", "200", "--out", fresh("nf4") + "/r"), "pixel_scale_arcsec")

@case(5, "lenslets pixel scale 1e30 arcsec")
def _():
    cfg = toml_with(("[sensor]\n", "[sensor]\n[sensor.lenslets]\npixel_scale_arcsec = 1e30\n"))
    return refused(run("simulate", "--config", cfg, "--frames", "200", "--out", fresh("nf5") + "/r"), "pixel_scale_arcsec")

@case(5, "an unstable loop's simulation says it diverged")
def _():
    d = fresh("div") + "/r"
    rc, out, err = run("simulate", "--config", SMALL, "--frames", "400", "--gain", "2.5", "--out", d)
    try:
        s = json.load(open(f"{d}/summary.json"))
    except Exception:
        return False
    return "diverged" in err and isinstance(s.get("diverged"), dict)

@case(5, "no NaN in any output file of a good run")
def _():
    d = fresh("nan") + "/r"
    run("simulate", "--config", SMALL, "--frames", "300", "--out", d)
    text = open(f"{d}/summary.json").read() + open(f"{d}/frames.csv").read()
    return "NaN" not in text and "nan" not in text.lower().replace("nanc", "")

# 6. Errors that name the right thing.
@case(6, "missing config file exits 2")
def _():
    return refused(run("stability", "--config", f"{TMP}/nope.toml"), "nope.toml")

@case(6, "invalid UTF-8 in a config names the position")
def _():
    p = os.path.join(TMP, "bad-utf8.toml")
    open(p, "wb").write(open(SMALL, "rb").read().replace(b"small test", b"sm\xffall"))
    return refused(run("stability", "--config", p), "line ", "column ")

@case(6, "--gain -inf is refused as a value, not an unknown argument")
def _():
    rc, out, err = run("stability", "--gain", "-inf")
    return refused((rc, out, err), "--gain") and "unexpected argument" not in err

@case(6, "--magnitude 80 names --magnitude and its range")
def _():
    return refused(run("simulate", "--config", SMALL, "--frames", "200", "--magnitude", "80", "--out", fresh("mag") + "/r"), "magnitude")

@case(6, "--r0 -1 is refused as a value")
def _():
    r = run("simulate", "--config", SMALL, "--r0", "-1", "--out", fresh("r0") + "/r")
    return refused(r, "r0") and "unexpected argument" not in r[2]

def design_file():
    path = os.path.join(TMP, "small-design.fits")
    if not os.path.exists(path):
        run("design", "--config", SMALL, "--out", path, timeout=300)
    return open(path, "rb").read()

@case(6, "a corrupt FITS header card is not called truncated")
def _():
    b = bytearray(design_file())
    i = b.index(b"NAXIS1  =", 2880)
    b[i + 10:i + 30] = b"  'garbage'  ()()() "
    p = os.path.join(TMP, "corrupt.fits")
    open(p, "wb").write(b)
    rc, out, err = run("run", "--design", p, *LIVE)
    return rc == 2 and "truncated" not in err and "corrupt.fits" in err

@case(6, "a NaN in a design matrix names the file and the HDU")
def _():
    import struct
    b = bytearray(design_file())
    i = b.index(b"EXTNAME = 'RECON")
    start = (i // 2880 + 1) * 2880
    while b[start - 2880:start].find(b"END     ") < 0:
        start += 2880
    b[start:start + 8] = struct.pack(">d", float("nan"))
    p = os.path.join(TMP, "nan.fits")
    open(p, "wb").write(b)
    rc, out, err = run("run", "--design", p, *LIVE)
    return rc == 2 and "nan.fits" in err and "RECON" in err

@case(6, "a missing design file exits 2")
def _():
    return refused(run("run", "--design", f"{TMP}/none.fits", *LIVE), "none.fits")


# ---------- issue 24: a shared lab machine (classes S1-S8) ----------
import socket


def design_path():
    design_file()
    return os.path.join(TMP, "small-design.fits")


class Live:
    """`wtao run` on streams of its own folder (MILK_SHM_DIR), with a WFS stream written once by
    `wtao bench camera`; optionally `wtao display` on it. Killed on exit."""

    def __init__(self, name, display=False):
        self.d = fresh(name)
        self.env = dict(os.environ, MILK_SHM_DIR=self.d)
        self.procs = []
        self.name = "hl"
        self.url = None
        try:
            self.start(display)
        except BaseException:
            self.__exit__()
            raise

    def start(self, display):
        self.spawn("run", "--design", design_path(), "--wfs", "w", "--tweeter", "t", "--woofer", "x",
                   "--name", self.name, "--wait", "semaphore")
        self.wait_for(f"{self.d}/{self.name}.ctl.sock")
        subprocess.run([WTAO, "bench", "camera", "--wfs", "w", "--design", design_path(), "--rate", "100",
                        "--frames", "2"], env=self.env, cwd=TMP, capture_output=True, timeout=60)
        end = time.time() + 60
        while not self.ctl("status").get("status", {}).get("attached"):
            if time.time() > end:
                raise RuntimeError("the loop never attached its WFS stream")
            time.sleep(0.05)
        if display:
            p = self.spawn("display", "--design", design_path(), "--wfs", "w", "--tweeter", "t", "--woofer",
                           "x", "--name", self.name, stdout=subprocess.PIPE)
            line = p.stdout.readline().decode()
            self.url = line.split("wtao display: ", 1)[1].strip()
            self.port = int(self.url.split(":")[2].split("/")[0])
            self.token = self.url.split("token=", 1)[1] if "token=" in self.url else ""

    def spawn(self, *args, stdout=subprocess.DEVNULL):
        p = subprocess.Popen([WTAO, *args], env=self.env, cwd=TMP, stdout=stdout, stderr=subprocess.DEVNULL)
        self.procs.append(p)
        return p

    def wait_for(self, path, seconds=60):
        end = time.time() + seconds
        while not os.path.exists(path):
            if time.time() > end:
                raise RuntimeError(f"{path} never appeared")
            time.sleep(0.05)

    def ctl(self, *args, timeout=30):
        p = subprocess.run([WTAO, "ctl", "--name", self.name, *args, "--json"], env=self.env, cwd=TMP,
                           capture_output=True, text=True, timeout=timeout)
        return json.loads(p.stdout) if p.stdout.strip() else {"ok": False, "message": p.stderr}

    def closed(self):
        return self.ctl("status")["status"]["closed"]

    def http(self, head, body=""):
        s = socket.create_connection(("127.0.0.1", self.port), timeout=30)
        s.sendall((head + f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n"
                   + body).encode())
        reply = b""
        while True:
            b = s.recv(65536)
            if not b:
                break
            reply += b
        s.close()
        text = reply.decode(errors="replace")
        return int(text[9:12]), text

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for p in reversed(self.procs):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
        return False


def attack_stays_closed(head, body):
    with Live("disp", display=True) as l:
        host = f"127.0.0.1:{l.port}"
        code, text = l.http(head.format(host=host, port=l.port, token=l.token), body)
        return code >= 400 and '"ok":true' not in text and l.closed()


# S1. The display acts only for its own page, with the run's secret and a confirmation.
@case("S1", "a cross-origin text/plain POST does not open the loop")
def _():
    return attack_stays_closed("POST /api/ctl HTTP/1.1\r\nHost: {host}\r\nOrigin: http://evil.example\r\n"
                               "Content-Type: text/plain\r\n", '{"cmd":"open"}')

@case("S1", "a cross-origin form POST does not open the loop")
def _():
    return attack_stays_closed("POST /api/ctl HTTP/1.1\r\nHost: {host}\r\nOrigin: http://evil.example\r\n"
                               "Content-Type: application/x-www-form-urlencoded\r\n", 'cmd=open')

@case("S1", "a JSON POST without the run's secret does not open the loop")
def _():
    return attack_stays_closed("POST /api/ctl HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n",
                               '{"cmd":"open"}')

@case("S1", "DNS rebinding: a POST naming a foreign Host does not open the loop")
def _():
    return attack_stays_closed("POST /api/ctl HTTP/1.1\r\nHost: evil.example:{port}\r\nX-Wtao-Token: {token}\r\n"
                               "Content-Type: application/json\r\n", '{"cmd":"open"}')

@case("S1", "a POST with the secret but no server-side confirmation does not open the loop")
def _():
    with Live("disp", display=True) as l:
        head = (f"POST /api/ctl HTTP/1.1\r\nHost: 127.0.0.1:{l.port}\r\nX-Wtao-Token: {l.token}\r\n"
                "Content-Type: application/json\r\n")
        code, text = l.http(head, '{"cmd":"open"}')
        return '"ok":true' not in text and l.closed()

@case("S1", "DNS rebinding: GET /api/info and / for a foreign Host are refused")
def _():
    with Live("disp", display=True) as l:
        a = l.http(f"GET /api/info HTTP/1.1\r\nHost: evil.example:{l.port}\r\nX-Wtao-Token: {l.token}\r\n")[0]
        b = l.http(f"GET / HTTP/1.1\r\nHost: evil.example:{l.port}\r\n")[0]
        return a >= 400 and b >= 400

@case("S1", "no CORS: a preflight gets no Access-Control-Allow header")
def _():
    with Live("disp", display=True) as l:
        code, text = l.http(f"OPTIONS /api/ctl HTTP/1.1\r\nHost: 127.0.0.1:{l.port}\r\nOrigin: http://evil.example\r\n"
                            "Access-Control-Request-Method: POST\r\n")
        return "access-control-allow" not in text.lower()

@case("S1", "the printed URL carries a per-run secret of 128 bits or more")
def _():
    with Live("disp", display=True) as l:
        return len(l.token) >= 32


# S2. Stream and loop names stay inside the stream folder; links are not followed to create.
def live_args(**names):
    a = {"wfs": "hw", "tweeter": "ht", "woofer": "hx", "name": "hn"}
    a.update(names)
    return ["--design", design_path()] + [x for k, v in a.items() for x in (f"--{k}", v)] + [
        "--frames", "1", "--timeout-ms", "10"]

def in_shm(name):
    d = fresh(name)
    return d, dict(os.environ, MILK_SHM_DIR=d)

@case("S2", "run --name ../x is refused naming --name")
def _():
    d, env = in_shm("n1")
    return refused(run("run", *live_args(name="../x"), env=env, timeout=10), "--name")

@case("S2", "run --wfs '' is refused naming --wfs")
def _():
    d, env = in_shm("n2")
    return refused(run("run", *live_args(wfs=""), env=env, timeout=10), "--wfs")

@case("S2", "run --tweeter a/b is refused naming --tweeter")
def _():
    d, env = in_shm("n3")
    return refused(run("run", *live_args(tweeter="a/b"), env=env, timeout=10), "--tweeter")

@case("S2", "run --woofer of 300 characters is refused naming --woofer")
def _():
    d, env = in_shm("n4")
    return refused(run("run", *live_args(woofer="x" * 300), env=env, timeout=10), "--woofer")

@case("S2", "ctl --name ../x is refused naming --name")
def _():
    d, env = in_shm("n5")
    return refused(run("ctl", "--name", "../x", "status", env=env, timeout=10), "--name")

@case("S2", "display --wfs ../w is refused naming --wfs")
def _():
    d, env = in_shm("n6")
    return refused(run("display", "--design", design_path(), "--wfs", "../w", "--tweeter", "t", "--woofer", "x",
                       env=env, timeout=10), "--wfs")

@case("S2", "simulate --live --woofer x/../y is refused naming --woofer")
def _():
    d, env = in_shm("n7")
    return refused(run("simulate", "--config", SMALL, "--frames", "5", "--live", "--wfs", "w", "--tweeter", "t",
                       "--woofer", "x/../y", "--out", f"{d}/r", env=env, timeout=10), "--woofer")

@case("S2", "a dangling link at a mirror stream's name creates nothing where it points")
def _():
    d, env = in_shm("n8")
    far = fresh("n8-far")
    os.symlink(f"{far}/planted.im.shm", f"{d}/ht.im.shm")
    run("run", *live_args(), env=env, timeout=10)
    return not os.path.exists(f"{far}/planted.im.shm")

@case("S2", "a link at a mirror stream's name to another file leaves that file as it was")
def _():
    d, env = in_shm("n9")
    victim = os.path.join(fresh("n9-far"), "victim.txt")
    open(victim, "w").write("keep")
    os.symlink(victim, f"{d}/hx.im.shm")
    r = run("run", *live_args(), env=env, timeout=10)
    return open(victim).read() == "keep" and r[0] == 2

@case("S2", "mirror streams are created not world-writable")
def _():
    d, env = in_shm("n10")
    p = subprocess.Popen([WTAO, "run", *live_args()[:-4]], env=env, cwd=TMP, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    try:
        end = time.time() + 60
        while not os.path.exists(f"{d}/hx.im.shm") and time.time() < end:
            time.sleep(0.05)
        time.sleep(0.2)
        return all(os.stat(f"{d}/{n}.im.shm").st_mode & 0o002 == 0 for n in ("ht", "hx"))
    finally:
        p.terminate()
        p.wait(timeout=20)


# S3. Temporary files: exclusive, never through a planted link; stale ones cleaned.
def next_pids(n=400):
    last = int(open("/proc/sys/kernel/ns_last_pid").read())
    return range(last + 1, last + 1 + n)

def dead_pid():
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid

@case("S3", "links planted at the predictable .tmp-PID-NAME beside an output are not followed")
def _():
    d = fresh("t1")
    victim = f"{d}/victim.txt"
    open(victim, "w").write("keep")
    for pid in next_pids():
        os.symlink(victim, f"{d}/.tmp-{pid}-out.csv")
    rc, _, _ = run(*STEP, "--csv", f"{d}/out.csv")
    return rc == 0 and open(victim).read() == "keep"

@case("S3", "links planted at a device output's temporary name are not followed")
def _():
    d = fresh("t2")
    victim = f"{d}/victim.txt"
    open(victim, "w").write("keep")
    h = 0xcbf29ce484222325
    for b in b"/dev/null":
        h = ((h ^ b) * 0x100000001b3) & 0xFFFFFFFFFFFFFFFF
    for pid in next_pids():
        os.symlink(victim, f"{d}/.wtao-{pid}-{h:016x}-null")
    rc, _, _ = run(*STEP, "--csv", "/dev/null", env=dict(os.environ, TMPDIR=d))
    return rc == 0 and open(victim).read() == "keep"

@case("S3", "a temporary left by a killed run is removed by the next write")
def _():
    d = fresh("t3")
    stale = f"{d}/.tmp-{dead_pid()}-out.csv"
    open(stale, "w").write("half")
    rc, _, _ = run(*STEP, "--csv", f"{d}/out.csv")
    return rc == 0 and not os.path.exists(stale)

@case("S3", "a temporary of a live process is left alone")
def _():
    d = fresh("t4")
    live = f"{d}/.tmp-{os.getpid()}-out.csv"
    open(live, "w").write("mine")
    rc, _, _ = run(*STEP, "--csv", f"{d}/out.csv")
    return rc == 0 and os.path.exists(live)

@case("S3", "a stale AOT spool of a killed run is removed by the next one")
def _():
    d = fresh("t5")
    stale = f"{d}/.tmp-{dead_pid()}-run.aot.fits.spool"
    open(stale, "w").write("x" * 1000)
    rc, _, _ = run("simulate", "--config", SMALL, "--frames", "30", "--threads", "1", "--out", f"{d}/r",
                   "--aot", f"{d}/run.aot.fits", timeout=300)
    return rc == 0 and not os.path.exists(stale)


# S4. An output is never the same file as an input or another output of the command.
@case("S4", "design --out onto its own --config is refused, the config kept")
def _():
    d = fresh("s1")
    shutil.copy(SMALL, f"{d}/c.toml")
    before = open(f"{d}/c.toml").read()
    return refused(run("design", "--config", f"{d}/c.toml", "--out", f"{d}/c.toml"), "--out") and \
        open(f"{d}/c.toml").read() == before

@case("S4", "design --out onto a hard link of its --config is refused")
def _():
    d = fresh("s2")
    shutil.copy(SMALL, f"{d}/c.toml")
    os.link(f"{d}/c.toml", f"{d}/h.fits")
    return refused(run("design", "--config", f"{d}/c.toml", "--out", f"{d}/h.fits"), "--out")

@case("S4", "design --out through a symlink to its --config is refused")
def _():
    d = fresh("s3")
    shutil.copy(SMALL, f"{d}/c.toml")
    os.symlink("c.toml", f"{d}/l.fits")
    return refused(run("design", "--config", f"{d}/c.toml", "--out", f"{d}/l.fits"), "--out")

@case("S4", "run --telemetry onto its --design is refused before any work")
def _():
    d, env = in_shm("s4")
    shutil.copy(design_path(), f"{d}/d.fits")
    args = live_args()
    args[1] = f"{d}/d.fits"
    return refused(run("run", *args, "--telemetry", f"{d}/./d.fits", env=env, timeout=20), "--telemetry")

@case("S4", "identify --out onto its telemetry is refused")
def _():
    d = fresh("s5")
    run("simulate", "--config", SMALL, "--frames", "50", "--threads", "1", "--out", f"{d}/r", timeout=300)
    t = f"{d}/r/telemetry.fits"
    before = open(t, "rb").read()
    r = run("identify", t, "--config", SMALL, "--apply", design_path(), "--out", t, timeout=300)
    return refused(r, "--out") and open(t, "rb").read() == before

@case("S4", "simulate --aot onto the report's telemetry.fits is refused")
def _():
    d = fresh("s6")
    return refused(run("simulate", "--config", SMALL, "--frames", "20", "--out", f"{d}/r", "--aot",
                       f"{d}/r/telemetry.fits", timeout=120), "--aot")

@case("S4", "simulate --aot onto the report's summary.json is refused")
def _():
    d = fresh("s7")
    return refused(run("simulate", "--config", SMALL, "--frames", "20", "--out", f"{d}/r", "--aot",
                       f"{d}/r/summary.json", timeout=120), "--aot")

@case("S4", "step-response --plot onto its own --csv is refused")
def _():
    d = fresh("s8")
    return refused(run(*STEP, "--csv", f"{d}/a.png", "--plot", f"{d}/a.png"), "--plot")


# S5. Other processes do not confuse the loop: its mirrors and its socket are its own.
@case("S5", "a second loop on the same mirror streams is refused naming the first's PID")
def _():
    with Live("o1") as l:
        r = subprocess.run([WTAO, "run", "--design", design_path(), "--wfs", "w2", "--tweeter", "t",
                            "--woofer", "x", "--name", "other", "--wait", "semaphore"], env=l.env, cwd=TMP,
                           capture_output=True, text=True, timeout=20)
        return refused((r.returncode, r.stdout, r.stderr), "--tweeter", f"PID {l.procs[0].pid}") and l.closed()

@case("S5", "one loop's exit leaves another loop's socket in place")
def _():
    with Live("o2") as l:
        os.remove(f"{l.d}/{l.name}.ctl.sock")
        b = l.spawn("run", "--design", design_path(), "--wfs", "w2", "--tweeter", "t2", "--woofer", "x2",
                    "--name", l.name, "--wait", "semaphore")
        l.wait_for(f"{l.d}/{l.name}.ctl.sock")
        first = l.procs[0]
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=20)
        return os.path.exists(f"{l.d}/{l.name}.ctl.sock") and l.ctl("status").get("ok") is True

@case("S5", "a mirror stream truncated by another process stops the loop with its summary, no SIGBUS")
def _():
    with Live("o4") as l:
        os.truncate(f"{l.d}/x.im.shm", 0)
        subprocess.run([WTAO, "bench", "camera", "--wfs", "w", "--design", design_path(), "--rate", "100",
                        "--frames", "5"], env=l.env, cwd=TMP, capture_output=True, timeout=60)
        first = l.procs[0]
        try:
            rc = first.wait(timeout=20)
        except subprocess.TimeoutExpired:
            return False
        return rc == 0 and not os.path.exists(f"{l.d}/{l.name}.ctl.sock")

@case("S5", "a WFS stream truncated by another process stops the loop with its summary, no SIGBUS")
def _():
    with Live("o5") as l:
        os.truncate(f"{l.d}/w.im.shm", 0)
        first = l.procs[0]
        try:
            rc = first.wait(timeout=20)
        except subprocess.TimeoutExpired:
            return False
        return rc == 0

@case("S5", "--woofer the same stream as --tweeter is refused")
def _():
    d, env = in_shm("o3")
    return refused(run("run", *live_args(woofer="ht"), env=env, timeout=10), "--woofer")


# S6. The ctl socket: no client delays status or stop; sizes and counts bounded.
def sock(l):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(f"{l.d}/{l.name}.ctl.sock")
    return s

def timed_status(l):
    t = time.time()
    ok = l.ctl("status", timeout=30).get("ok")
    return ok, time.time() - t

@case("S6", "status is answered within 1 s while 5 idle clients are connected")
def _():
    with Live("c1") as l:
        idle = [sock(l) for _ in range(5)]
        time.sleep(0.1)
        ok, dt = timed_status(l)
        for s in idle:
            s.close()
        return ok and dt < 1.0

@case("S6", "stop is answered within 1 s while a client dribbles a byte every 0.3 s")
def _():
    with Live("c2") as l:
        s = sock(l)
        import threading
        def dribble():
            try:
                for _ in range(40):
                    s.send(b" ")
                    time.sleep(0.3)
            except OSError:
                pass
        threading.Thread(target=dribble, daemon=True).start()
        time.sleep(0.5)
        t = time.time()
        ok = l.ctl("stop", timeout=30).get("ok")
        return ok and time.time() - t < 1.0

@case("S6", "a 64 MB request line is cut off and the loop answers status after it")
def _():
    with Live("c3") as l:
        s = sock(l)
        try:
            s.settimeout(10)
            for _ in range(64):
                s.sendall(b"x" * (1 << 20))
        except OSError:
            pass
        s.close()
        ok, dt = timed_status(l)
        return ok and dt < 1.0

@case("S6", "a reference of 10^12 frames is refused and the loop stays responsive")
def _():
    with Live("c4") as l:
        l.ctl("open")
        s = sock(l)
        s.settimeout(10)
        s.sendall(b'{"cmd":"reference","frames":1000000000000}\n')
        try:
            reply = json.loads(s.makefile().readline())
        except (OSError, ValueError):
            reply = {"ok": True}
        ok, dt = timed_status(l)
        return reply.get("ok") is False and ok and dt < 1.0

@case("S6", "closing the loop during a long reference recording is not frozen")
def _():
    with Live("c5") as l:
        l.ctl("open")
        s = sock(l)
        s.sendall(b'{"cmd":"reference","frames":100000}\n')
        time.sleep(0.3)
        closed = l.ctl("close", timeout=10).get("ok")
        st = l.ctl("status")["status"]
        return closed and st["closed"]

@case("S6", "wtao ctl does not buffer a 256 MB reply without end")
def _():
    d, env = in_shm("c6")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(f"{d}/fake.ctl.sock")
    srv.listen(1)
    import threading
    def serve():
        c, _ = srv.accept()
        try:
            c.recv(4096)
            for _ in range(256):
                c.sendall(b"x" * (1 << 20))
        except OSError:
            pass
        c.close()
    threading.Thread(target=serve, daemon=True).start()
    p = subprocess.Popen([WTAO, "ctl", "--name", "fake", "status"], env=env, cwd=TMP,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    peak_kb, end = 0, time.time() + 60
    while p.poll() is None and time.time() < end:
        try:
            hwm = [l for l in open(f"/proc/{p.pid}/status") if l.startswith("VmHWM")]
            peak_kb = max(peak_kb, int(hwm[0].split()[1])) if hwm else peak_kb
        except OSError:
            pass
        time.sleep(0.01)
    timely = p.poll() is not None
    if not timely:
        p.kill()
        p.wait()
    srv.close()
    return timely and p.returncode != 0 and peak_kb < 64 * 1024


def main():
    if not os.path.exists(WTAO):
        sys.exit(f"no wtao binary at {WTAO}: build it with cargo build --release -p wtao-cli")
    tally = {}
    for cls, name, f in CASES:
        if ONLY and str(cls) not in ONLY:
            continue
        try:
            ok = f()
        except Exception as e:  # a case that cannot even run is not clean
            ok = False
            name += f" ({type(e).__name__}: {e})"
        if ok == "skip":
            print(f"  skip  {cls}  {name}")
            continue
        t = tally.setdefault(cls, [0, 0])
        t[0] += 1
        t[1] += bool(ok)
        print(f"  {'clean' if ok else 'NOT  '} {cls}  {name}", flush=True)
    print("\nclass  cases  clean")
    for cls in sorted(tally, key=str):
        print(f"  {cls!s:<4}   {tally[cls][0]:>3}    {tally[cls][1]:>3}")
    shutil.rmtree(TMP, ignore_errors=True)


if __name__ == "__main__":
    main()
