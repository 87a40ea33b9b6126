// The xrloc stream client for game engines (protocol xrloc/1, docs/stream.md of xrloc): no
// UnityEngine dependency, so it builds with Mono's mcs, .NET and Unity alike.
//
//   var c = new XrlocClient("ws://192.168.1.20:8000/v1/stream", frame: "unity");
//   c.Start();                                   // connects, reconnects with back-off
//   ...each frame (Unity: LateUpdate)...
//   Vec3 p; if (c.TryPredict("70b3d5499a1c0001", out p)) { ... }
//   c.DispatchEvents(m => Debug.Log(Json.S(m["type"])));   // hello, tag events, errors, on your thread
//
// The receive loop runs on a worker thread; the newest fix of each tag is kept under a lock, so the
// engine reads the latest pose whenever it draws. Other messages queue (bounded) until the engine's
// thread takes them with DispatchEvents. Clock sync: NTP-style ping/pong, the offset from the
// sample with the smallest round trip of the last 16 (good to half that round trip).
using System;
using System.Collections.Generic;
using System.Diagnostics;
using System.Net.WebSockets;
using System.Text;
using System.Threading;
using System.Threading.Tasks;

namespace Xrloc
{
    public struct Vec3
    {
        public double X, Y, Z;
        public Vec3(double x, double y, double z) { X = x; Y = y; Z = z; }
        public override string ToString() { return "(" + X.ToString("F4") + ", " + Y.ToString("F4") + ", " + Z.ToString("F4") + ")"; }
    }

    /// <summary>One location message: a tag's position in the subscribed frame (its unit, per second).</summary>
    public sealed class Fix
    {
        public string Tag;
        public long Seq, Frame;
        /// <summary>Measurement time and send time on the server clock (Unix us).</summary>
        public double TUs, SentUs;
        /// <summary>When this client read it, on the client clock (us).</summary>
        public double ReceivedUs;
        public Vec3 Pos, Vel;
        /// <summary>3 x 3 covariance, row major (unit squared).</summary>
        public double[] Cov = new double[9];
        public string State;
        public double? PStatic;
        public int Receivers;
        public double LatencyUs;

        public const double PredictMaxS = 0.1;

        /// <summary>Where the tag is at server time tUs: moved on by its velocity, at most 100 ms either way.</summary>
        public Vec3 Predict(double tUs)
        {
            double dt = Math.Max(-PredictMaxS, Math.Min(PredictMaxS, (tUs - TUs) * 1e-6));
            return new Vec3(Pos.X + Vel.X * dt, Pos.Y + Vel.Y * dt, Pos.Z + Vel.Z * dt);
        }

        internal static Vec3 V(object o)
        {
            var l = Json.L(o);
            if (l == null || l.Count < 3) return new Vec3();
            return new Vec3(Json.D(l[0]), Json.D(l[1]), Json.D(l[2]));
        }

        internal static Fix From(Dictionary<string, object> m, double receivedUs)
        {
            var f = new Fix();
            f.Tag = Json.S(Json.Get(m, "tag"));
            f.Seq = (long)Json.D(Json.Get(m, "seq"), 0);
            f.Frame = (long)Json.D(Json.Get(m, "frame"), 0);
            f.TUs = Json.D(Json.Get(m, "t_us"), 0);
            f.SentUs = Json.D(Json.Get(m, "sent_us"), 0);
            f.LatencyUs = Json.D(Json.Get(m, "latency_us"), 0);
            f.ReceivedUs = receivedUs;
            f.Pos = V(Json.Get(m, "pos"));
            f.Vel = V(Json.Get(m, "vel"));
            var cov = Json.L(Json.Get(m, "cov"));
            if (cov != null && cov.Count == 3)
                for (int i = 0; i < 3; i++)
                {
                    var row = Json.L(cov[i]);
                    for (int j = 0; j < 3 && row != null && j < row.Count; j++) f.Cov[3 * i + j] = Json.D(row[j]);
                }
            f.State = Json.S(Json.Get(m, "state"));
            object ps = Json.Get(m, "p_static");
            f.PStatic = ps is double ? (double?)(double)ps : null;
            var q = Json.O(Json.Get(m, "quality"));
            f.Receivers = (int)Json.D(Json.Get(q, "receivers"), 0);
            return f;
        }
    }

    /// <summary>NTP-style offset (server minus client, us) from the lowest-RTT of the recent round trips.</summary>
    public sealed class ClockSync
    {
        readonly int window;
        readonly List<double[]> samples = new List<double[]>();  // {offset, rtt}
        public int Count;

        public ClockSync(int window = 16) { this.window = window; }

        public void Add(double t0, double t1, double t2, double t3)
        {
            lock (samples)
            {
                samples.Add(new[] { ((t1 - t0) + (t2 - t3)) / 2.0, Math.Max(0.0, (t3 - t0) - (t2 - t1)) });
                if (samples.Count > window) samples.RemoveAt(0);
                Count++;
            }
        }

        double[] Best()
        {
            lock (samples)
            {
                double[] b = null;
                foreach (var s in samples) if (b == null || s[1] < b[1]) b = s;
                return b;
            }
        }

        public double? OffsetUs { get { var b = Best(); return b == null ? (double?)null : b[0]; } }
        public double? RttUs { get { var b = Best(); return b == null ? (double?)null : b[1]; } }
        public void Reset() { lock (samples) samples.Clear(); }
    }

    public sealed class XrlocClient : IDisposable
    {
        public const int EventsMax = 1024;
        const int BurstPings = 5;          // right after connecting, 20 ms apart: a first offset at once
        const int BurstGapMs = 20;
        const double ReconnectBaseS = 0.25, ReconnectMaxS = 10.0;

        public readonly string Url;
        public string Frame;
        public string[] Tags;
        public double? MaxRateHz;
        public readonly string Token;
        public int PingIntervalMs = 1000;
        /// <summary>The client clock in microseconds (default: Unix time from a monotonic stopwatch).</summary>
        public Func<double> Clock;
        public readonly ClockSync Sync = new ClockSync();

        public long Received, Fixes, Connections, EventsDropped;
        /// <summary>When the hello arrived (client clock): Hello["server_time_us"] minus it is a coarse offset.</summary>
        public double HelloReceivedUs;
        public volatile bool Connected;
        public Dictionary<string, object> Hello { get { lock (gate) return hello; } }
        public Dictionary<string, object> LastError { get { lock (gate) return lastError; } }

        readonly object gate = new object();
        readonly Dictionary<string, Fix> latest = new Dictionary<string, Fix>();
        readonly Queue<Dictionary<string, object>> events = new Queue<Dictionary<string, object>>();
        readonly SemaphoreSlim sendLock = new SemaphoreSlim(1, 1);
        readonly Random jitter = new Random();
        Dictionary<string, object> hello, lastError;
        CancellationTokenSource cts;
        Task loop;
        ClientWebSocket ws;
        long ids;

        // The stopwatch starts first and both clocks are read once before the anchor is taken: the
        // first call of each can JIT-compile for milliseconds, which would offset the anchor by as much.
        static readonly Stopwatch sinceStart = Stopwatch.StartNew();
        static readonly double unixAtStartUs = Anchor();

        static double StopwatchUs() { return sinceStart.ElapsedTicks * (1e6 / Stopwatch.Frequency); }

        static double WallUs() { return (DateTime.UtcNow - new DateTime(1970, 1, 1, 0, 0, 0, DateTimeKind.Utc)).Ticks / 10.0; }

        static double Anchor()
        {
            WallUs();
            StopwatchUs();
            double sw = StopwatchUs();
            return WallUs() - sw;
        }

        public static double UnixMicros()
        {
            return unixAtStartUs + StopwatchUs();
        }

        public XrlocClient(string url, string frame = "unity", string[] tags = null, double? maxRateHz = null,
                           string token = null)
        {
            Url = url;
            Frame = frame;
            Tags = tags;
            MaxRateHz = maxRateHz;
            Token = token;
            Clock = UnixMicros;
        }

        // -- lifecycle ----------------------------------------------------------------------------

        public void Start()
        {
            if (loop != null) return;
            cts = new CancellationTokenSource();
            loop = Task.Run(() => Run(cts.Token));
        }

        public void Stop()
        {
            if (loop == null) return;
            cts.Cancel();
            try { loop.Wait(2000); } catch (AggregateException) { }
            loop = null;
        }

        public void Dispose() { Stop(); }

        // -- what the engine reads ----------------------------------------------------------------

        public double? ClockOffsetUs { get { return Sync.OffsetUs; } }
        public double? ClockRttUs { get { return Sync.RttUs; } }

        /// <summary>Now on the server clock (us); null before the first pong.</summary>
        public double? ServerTimeUs()
        {
            var off = Sync.OffsetUs;
            return off.HasValue ? Clock() + off.Value : (double?)null;
        }

        public bool TryGetLatest(string tag, out Fix fix)
        {
            lock (gate) return latest.TryGetValue(tag, out fix);
        }

        public List<string> TagsSeen()
        {
            lock (gate) { var l = new List<string>(latest.Keys); l.Sort(StringComparer.Ordinal); return l; }
        }

        /// <summary>The tag's position at server time tUs (default: now), from its latest fix and velocity.</summary>
        public bool TryPredict(string tag, out Vec3 pos, double? tUs = null)
        {
            Fix f;
            pos = new Vec3();
            if (!TryGetLatest(tag, out f)) return false;
            double t = tUs ?? ServerTimeUs() ?? (f.TUs + (Clock() - f.ReceivedUs) + f.LatencyUs);
            pos = f.Predict(t);
            return true;
        }

        /// <summary>Hand every queued non-location message (hello, tag, status, error, pong, subscribed)
        /// to handler on the caller's thread; returns how many.</summary>
        public int DispatchEvents(Action<Dictionary<string, object>> handler)
        {
            int n = 0;
            while (true)
            {
                Dictionary<string, object> m;
                lock (gate)
                {
                    if (events.Count == 0) return n;
                    m = events.Dequeue();
                }
                handler(m);
                n++;
            }
        }

        // -- requests -----------------------------------------------------------------------------

        /// <summary>Change the subscription (null arguments stay as they are); the reply comes as a
        /// "subscribed" (or "error") event. Kept for reconnects once granted.</summary>
        public Task Subscribe(string frame = null, string[] tags = null, double? maxRateHz = null, bool allTags = false)
        {
            var sb = new StringBuilder("{\"type\":\"subscribe\",\"id\":\"sub" + Interlocked.Increment(ref ids) + "\"");
            if (frame != null) sb.Append(",\"frame\":").Append(Json.Quote(frame));
            if (allTags) sb.Append(",\"tags\":null");
            else if (tags != null) sb.Append(",\"tags\":").Append(JsonList(tags));
            if (maxRateHz.HasValue) sb.Append(",\"max_rate_hz\":").Append(Json.Number(maxRateHz.Value));
            return Send(sb.Append('}').ToString());
        }

        static string JsonList(string[] items)
        {
            var parts = new string[items.Length];
            for (int i = 0; i < items.Length; i++) parts[i] = Json.Quote(items[i]);
            return "[" + string.Join(",", parts) + "]";
        }

        public string StreamUrl()
        {
            var q = new StringBuilder(Url.Contains("?") ? "&" : "?");
            q.Append("frame=").Append(Uri.EscapeDataString(Frame));
            if (Tags != null && Tags.Length > 0)
            {
                var esc = new string[Tags.Length];
                for (int i = 0; i < Tags.Length; i++) esc[i] = Uri.EscapeDataString(Tags[i]);
                q.Append("&tags=").Append(string.Join(",", esc));
            }
            if (MaxRateHz.HasValue) q.Append("&max_rate_hz=").Append(Json.Number(MaxRateHz.Value));
            return Url + q;
        }

        async Task Send(string text)
        {
            var sock = ws;
            if (sock == null || sock.State != WebSocketState.Open) return;
            var bytes = Encoding.UTF8.GetBytes(text);
            await sendLock.WaitAsync().ConfigureAwait(false);
            try { await sock.SendAsync(new ArraySegment<byte>(bytes), WebSocketMessageType.Text, true, CancellationToken.None).ConfigureAwait(false); }
            finally { sendLock.Release(); }
        }

        Task Ping()
        {
            return Send("{\"type\":\"ping\",\"id\":\"sync" + Interlocked.Increment(ref ids) + "\",\"client_time_us\":" + Json.Number(Clock()) + "}");
        }

        // -- the connection -----------------------------------------------------------------------

        async Task Run(CancellationToken stop)
        {
            int failures = 0;
            var buf = new byte[1 << 16];
            while (!stop.IsCancellationRequested)
            {
                long before = Interlocked.Read(ref Connections);
                var sock = new ClientWebSocket();
                if (!string.IsNullOrEmpty(Token)) sock.Options.SetRequestHeader("Authorization", "Bearer " + Token);
                Task pinger = null;
                try
                {
                    await sock.ConnectAsync(new Uri(StreamUrl()), stop).ConfigureAwait(false);
                    ws = sock;
                    var msg = new System.IO.MemoryStream();
                    while (sock.State == WebSocketState.Open && !stop.IsCancellationRequested)
                    {
                        var r = await sock.ReceiveAsync(new ArraySegment<byte>(buf), stop).ConfigureAwait(false);
                        if (r.MessageType == WebSocketMessageType.Close) break;
                        msg.Write(buf, 0, r.Count);
                        if (!r.EndOfMessage) continue;
                        double now = Clock();
                        string text = Encoding.UTF8.GetString(msg.GetBuffer(), 0, (int)msg.Length);
                        msg.SetLength(0);
                        if (r.MessageType == WebSocketMessageType.Text) Handle(text, now);
                        if (pinger == null && Hello != null && Interlocked.Read(ref Connections) > before)
                            pinger = Pinger(sock, stop);
                    }
                }
                catch (OperationCanceledException) { }
                catch (WebSocketException) { }
                catch (System.Net.Sockets.SocketException) { }
                catch (ObjectDisposedException) { }
                finally
                {
                    Connected = false;
                    ws = null;
                    try { if (sock.State == WebSocketState.Open) await sock.CloseAsync(WebSocketCloseStatus.NormalClosure, "bye", CancellationToken.None).ConfigureAwait(false); }
                    catch (Exception) { }
                    sock.Dispose();
                }
                if (stop.IsCancellationRequested) return;
                if (Interlocked.Read(ref Connections) > before) failures = 0;
                failures++;
                double delay = Math.Min(ReconnectBaseS * Math.Pow(2, failures - 1), ReconnectMaxS) * (0.8 + 0.4 * jitter.NextDouble());
                try { await Task.Delay(TimeSpan.FromSeconds(delay), stop).ConfigureAwait(false); }
                catch (OperationCanceledException) { return; }
            }
        }

        async Task Pinger(ClientWebSocket sock, CancellationToken stop)
        {
            try
            {
                for (int i = 0; i < BurstPings && ws == sock; i++)
                {
                    await Ping().ConfigureAwait(false);
                    await Task.Delay(BurstGapMs, stop).ConfigureAwait(false);
                }
                while (ws == sock && !stop.IsCancellationRequested)
                {
                    await Task.Delay(PingIntervalMs, stop).ConfigureAwait(false);
                    await Ping().ConfigureAwait(false);
                }
            }
            catch (Exception) { }  // the connection ended: the next one starts its own pinger
        }

        void Handle(string text, double now)
        {
            object doc;
            try { doc = Json.Parse(text); }
            catch (FormatException) { return; }
            var list = Json.L(doc);
            if (list != null) { foreach (var item in list) Dispatch(Json.O(item), now); }
            else Dispatch(Json.O(doc), now);
        }

        void Dispatch(Dictionary<string, object> m, double now)
        {
            if (m == null) return;
            string type = Json.S(Json.Get(m, "type"));
            if (type == null) return;
            Interlocked.Increment(ref Received);
            if (type == "location")
            {
                var f = Fix.From(m, now);
                if (f.Tag == null) return;
                lock (gate) latest[f.Tag] = f;
                Interlocked.Increment(ref Fixes);
                return;
            }
            if (type == "hello")
            {
                lock (gate)
                {
                    if (hello != null && Math.Abs(Json.D(Json.Get(m, "server_time_us"), 0) - Clock() - (Sync.OffsetUs ?? 0)) > 1e6)
                        Sync.Reset();  // another server, or its clock stepped
                    hello = m;
                    HelloReceivedUs = now;
                }
                Interlocked.Increment(ref Connections);
                Connected = true;
            }
            else if (type == "pong")
            {
                double t0 = Json.D(Json.Get(m, "client_time_us")), t1 = Json.D(Json.Get(m, "server_receive_us")),
                       t2 = Json.D(Json.Get(m, "server_send_us"));
                if (!double.IsNaN(t0) && !double.IsNaN(t1) && !double.IsNaN(t2)) Sync.Add(t0, t1, t2, now);
                return;
            }
            else if (type == "subscribed")
            {
                Frame = Json.S(Json.Get(m, "frame")) ?? Frame;
                var tags = Json.L(Json.Get(m, "tags"));
                if (tags == null) Tags = null;
                else { Tags = new string[tags.Count]; for (int i = 0; i < tags.Count; i++) Tags[i] = Json.S(tags[i]); }
                object r = Json.Get(m, "max_rate_hz");
                MaxRateHz = r is double ? (double?)(double)r : null;
            }
            else if (type == "error")
            {
                lock (gate) lastError = m;
            }
            lock (gate)
            {
                if (events.Count >= EventsMax) { events.Dequeue(); EventsDropped++; }
                events.Enqueue(m);
            }
        }
    }
}
