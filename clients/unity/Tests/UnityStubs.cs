// The few UnityEngine types XrlocTracker uses, so that the console test can compile it with mcs and
// drive OnEnable / LateUpdate / OnDisable as Unity would. Only for the test build: in Unity the
// real UnityEngine assembly is used and this file is not part of the package.
using System;

namespace UnityEngine
{
    public struct Vector3
    {
        public float x, y, z;
        public Vector3(float x, float y, float z) { this.x = x; this.y = y; this.z = z; }
        public override string ToString() { return "(" + x + ", " + y + ", " + z + ")"; }
    }

    public class Transform
    {
        public Vector3 position;
        public Vector3 offset;  // a module moved in the scene: TransformPoint adds it
        public Vector3 TransformPoint(Vector3 p) { return new Vector3(p.x + offset.x, p.y + offset.y, p.z + offset.z); }
    }

    public class MonoBehaviour
    {
        public Transform transform = new Transform();
    }

    [AttributeUsage(AttributeTargets.Field)]
    public class TooltipAttribute : Attribute
    {
        public TooltipAttribute(string text) { }
    }

    public static class Debug
    {
        public static int Warnings;
        public static void Log(object m) { Console.WriteLine("[unity log] " + m); }
        public static void LogWarning(object m) { Warnings++; Console.WriteLine("[unity warning] " + m); }
    }
}
