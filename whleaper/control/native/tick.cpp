// Native BalanceCore.tick (whleaper/control/core.py): estimate -> pendulum -> scheduled gain -> LQR -> leg
// IK step -> gravity feed-forward, in one call. Every block mirrors a Python function, named in its
// comment, with the same formulas in the same order, so the two agree to rounding (the Pinocchio
// algorithms are the same compiled instances the Python bindings call).
//
// The module is built by whleaper/control/native/__init__.py; whleaper/control/native/bridge.py turns BalanceCore's
// objects into the plain data of the constructor and the flat output back into a CoreOutput.

#include <pinocchio/algorithm/center-of-mass.hpp>
#include <pinocchio/algorithm/crba.hpp>
#include <pinocchio/algorithm/frames.hpp>
#include <pinocchio/algorithm/jacobian.hpp>
#include <pinocchio/algorithm/kinematics.hpp>
#include <pinocchio/algorithm/rnea.hpp>
#include <pinocchio/parsers/urdf.hpp>
#include <proxsuite/proxqp/dense/dense.hpp>

#include <pybind11/eigen.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include "bridge_state.hpp"
#include "command_decoder.hpp"
#include "mip_stream.hpp"
#include "mit_codec.hpp"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdio>
#include <limits>
#include <optional>
#include <stdexcept>
#include <string>
#include <vector>

namespace py = pybind11;
namespace pin = pinocchio;
using Vec3 = std::array<double, 3>;
using Eigen::MatrixXd;
using Eigen::VectorXd;

namespace {

constexpr double kPi = 3.14159265358979323846;
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr auto kLWA = pin::LOCAL_WORLD_ALIGNED;

// ---- small float helpers (whleaper/control/pendulum.py, whleaper/control/estimation.py) --------------------------

double dot(const Vec3& a, const Vec3& b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }

// estimation._skew_mul: a × b.
Vec3 cross(const Vec3& a, const Vec3& b) {
  return {a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]};
}

Vec3 to_vec3(const Eigen::Vector3d& v) { return {v[0], v[1], v[2]}; }

// pendulum._unit.
Vec3 unit(double x, double y, double z) {
  const double s = 1.0 / std::sqrt(x * x + y * y + z * z);
  return {x * s, y * s, z * s};
}

// Python's float `a % b` (the result takes the sign of b).
double py_mod(double a, double b) {
  double m = std::fmod(a, b);
  if (m != 0.0) {
    if ((b < 0.0) != (m < 0.0)) m += b;
  } else {
    m = std::copysign(0.0, b);
  }
  return m;
}

// ik._wrap.
double wrap(double angle) { return py_mod(angle + kPi, 2.0 * kPi) - kPi; }

double clamp(double x, double lo, double hi) { return std::min(std::max(x, lo), hi); }

// pendulum._contact: the rim point of a wheel (centre c, axle a) lowest along the normal n.
Vec3 contact(const Vec3& c, const Vec3& a, const Vec3& n, double radius) {
  const double na = n[0] * a[0] + n[1] * a[1] + n[2] * a[2];
  const double dx = na * a[0] - n[0], dy = na * a[1] - n[1], dz = na * a[2] - n[2];
  const double length = std::sqrt(dx * dx + dy * dy + dz * dz);
  if (length < 1e-9) return {c[0] - radius * n[0], c[1] - radius * n[1], c[2] - radius * n[2]};
  const double s = radius / length;
  return {c[0] + s * dx, c[1] + s * dy, c[2] + s * dz};
}

// pendulum._axis_inertia: moment of inertia about the unit axis u through `point` (default: the
// CoM), from dynamic parameters [m, m c, I_O] (I_O order xx, xy, yy, xz, yz, zz).
double axis_inertia(const Eigen::Matrix<double, 10, 1>& p, const Vec3& u, const Vec3* point = nullptr) {
  const double m = p[0], hx = p[1], hy = p[2], hz = p[3];
  const double ixx = p[4], ixy = p[5], iyy = p[6], ixz = p[7], iyz = p[8], izz = p[9];
  const double ux = u[0], uy = u[1], uz = u[2];
  const double i_o = (ixx * ux * ux + iyy * uy * uy + izz * uz * uz
                      + 2.0 * (ixy * ux * uy + ixz * ux * uz + iyz * uy * uz));
  const double cx = hx / m, cy = hy / m, cz = hz / m;
  const double cu = cx * ux + cy * uy + cz * uz;
  const double i_c = i_o - m * (cx * cx + cy * cy + cz * cz - cu * cu);
  if (point == nullptr) return i_c;
  const double dx = cx - (*point)[0], dy = cy - (*point)[1], dz = cz - (*point)[2];
  const double du = dx * ux + dy * uy + dz * uz;
  return i_c + m * (dx * dx + dy * dy + dz * dz - du * du);
}

std::string format(const char* fmt, double a, double b = 0.0) {
  char buf[160];
  std::snprintf(buf, sizeof buf, fmt, a, b);
  return buf;
}

template <typename T>
std::vector<T> get_list(const py::dict& d, const char* key) { return d[key].cast<std::vector<T>>(); }

// ---- the flat output of tick(): offsets after q_des (nj) and tau (nj) ------------------------------
// Vectors (3 each unless noted), then the scalars. bridge.py reads the same names from layout().
enum Vector : int {
  kRot = 0,           // world_R_base, row-major (9)
  kOmega = 9,         // base angular velocity, base frame
  kCom = 12,          // pendulum CoM
  kMid = 15,          // axle midpoint
  kAxleAxis = 18,     // y of the axle frame
  kForwardAxis = 21,  // x
  kNormalAxis = 24,   // z
  kCentreL = 27, kCentreR = 30,
  kAxleL = 33, kAxleR = 36,
  kContactL = 39, kContactR = 42,
  kKForward = 45,     // (4)
  kKYaw = 49,         // (2)
  kReference = 51,    // [x_ref, speed, θ_eq, 0] (4)
  kIkAxles = 55,      // IK axles left, right (6)
  kIkQ = 61,          // IK joint angles (n_ik) follow, then the scalars
};
const char* const kScalarNames[] = {
    "wheel_torque_left", "wheel_torque_right", "roll", "pitch", "yaw", "theta", "theta_dot", "x",
    "x_dot", "psi", "psi_dot", "m_p", "I_p", "l_p", "tilt_offset", "wheel_track", "yaw_inertia",
    "theta_eq", "torque_eq", "in_range", "x_ref", "psi_ref", "ik_steps", "ik_failures",
    "ik_converged", "refresh_targets", "slip"};
enum Scalar : int {
  kTorqueL, kTorqueR, kRoll, kPitch, kYaw, kTheta, kThetaDot, kX, kXDot, kPsi, kPsiDot, kMp, kIp,
  kLp, kTilt, kTrack, kYawInertia, kThetaEq, kTorqueEq, kInRange, kXRef, kPsiRef, kIkSteps,
  kIkFailures, kIkConverged, kRefreshTargets, kSlip, kNumScalars};

struct Leg {  // model.Leg
  std::vector<int> pose_idx, pose_idx_v;  // joint-array indices, Pinocchio velocity indices
  int wheel_joint_id, wheel_center_frame_id, wheel_parent_joint_id, wheel_idx;
  Eigen::Vector3d axle_in_parent;
  double wheel_forward_sign;
};

// lqr.GainSchedule._cell: cell index, fraction inside it, and whether x was inside the grid.
struct Cell { int k; double f; bool inside; };
Cell cell(double x, double x0, double dx, int n) {
  double s = (x - x0) / dx;
  const bool inside = -1e-9 <= s && s <= n - 1 + 1e-9;
  s = std::min(std::max(s, 0.0), n - 1.0);
  const int k = std::min(static_cast<int>(s), n - 2);
  return {k, s - k, inside};
}

class NativeCore {
 public:
  explicit NativeCore(const py::dict& spec) {
    // Model: the same free-flyer URDF model as model.RobotModel, plus the frames it added.
    pin::urdf::buildModel(spec["urdf_path"].cast<std::string>(), pin::JointModelFreeFlyer(), model_);
    const auto frame_names = get_list<std::string>(spec, "frame_names");
    const auto frame_parents = get_list<int>(spec, "frame_parents");
    const auto frame_placements = get_list<Eigen::Matrix4d>(spec, "frame_placements");
    const int urdf_frames = static_cast<int>(model_.nframes);
    if (static_cast<int>(frame_names.size()) < urdf_frames)
      throw std::invalid_argument("native model has more frames than the Python model");
    for (int f = 0; f < static_cast<int>(frame_names.size()); ++f) {
      if (f < urdf_frames) {
        if (model_.frames[f].name != frame_names[f])
          throw std::invalid_argument("frame " + std::to_string(f) + " is " + model_.frames[f].name +
                                      " natively but " + frame_names[f] + " in Python");
      } else {
        const Eigen::Matrix4d& m = frame_placements[f];
        model_.addFrame(pin::Frame(frame_names[f], frame_parents[f],
                                   pin::SE3(Eigen::Matrix3d(m.topLeftCorner<3, 3>()), Eigen::Vector3d(m.topRightCorner<3, 1>())),
                                   pin::OP_FRAME));
      }
    }
    if (model_.njoints != spec["njoints"].cast<int>() || model_.nq != spec["nq"].cast<int>() ||
        model_.nv != spec["nv"].cast<int>())
      throw std::invalid_argument("native model dimensions differ from the Python model");
    data_ = pin::Data(model_);
    model_ff_ = model_;
    data_ff_ = pin::Data(model_ff_);
    data_ik_ = pin::Data(model_);
    fext_.assign(model_ff_.njoints, pin::Force::Zero());

    // Joint-array <-> Pinocchio maps (RobotModel.configuration / velocity).
    nj_ = spec["num_joints"].cast<int>();
    rev_k_ = get_list<int>(spec, "rev_k");
    rev_q_ = get_list<int>(spec, "rev_q");
    cont_k_ = get_list<int>(spec, "cont_k");
    cont_q_ = get_list<int>(spec, "cont_q");
    idx_v_ = get_list<int>(spec, "idx_v");
    q_neutral_ = spec["q_neutral"].cast<VectorXd>();
    effort_ = spec["effort"].cast<VectorXd>();

    for (const auto& item : spec["legs"].cast<py::list>()) {  // left, right
      const auto d = item.cast<py::dict>();
      legs_.push_back({get_list<int>(d, "pose_idx"), get_list<int>(d, "pose_idx_v"),
                       d["wheel_joint_id"].cast<int>(), d["wheel_center_frame_id"].cast<int>(),
                       d["wheel_parent_joint_id"].cast<int>(), d["wheel_idx"].cast<int>(),
                       d["axle_in_parent"].cast<Eigen::Vector3d>(), d["wheel_forward_sign"].cast<double>()});
    }
    if (legs_.size() != 2) throw std::invalid_argument("expected two legs (left, right)");

    // Estimator (estimation.StateEstimator.__init__).
    imu_aligned_ = spec["imu_aligned"].cast<bool>();
    base_r_imu_ = spec["base_r_imu"].cast<Eigen::Matrix3d>();
    wheel_com_at_centre_ = spec["wheel_com_at_centre"].cast<bool>();
    slip_deadband_ = spec["slip_deadband"].cast<double>();
    radius_ = spec["wheel_radius"].cast<double>();
    wheel_mass_ = spec["wheel_mass"].cast<double>();
    spin_inertia_ = spec["wheel_spin_inertia"].cast<double>();
    g_ = spec["gravity"].cast<double>();
    weight_ = spec["weight"].cast<double>();
    dt_ = spec["dt"].cast<double>();

    // Gain schedule (lqr.GainSchedule.__init__): grid origins and steps, tables.
    const auto l_grid = get_list<double>(spec, "l_grid"), i_grid = get_list<double>(spec, "i_grid"),
               b_grid = get_list<double>(spec, "b_grid");
    l0_ = l_grid[0], dl_ = l_grid[1] - l_grid[0], nl_ = static_cast<int>(l_grid.size());
    i0_ = i_grid[0], di_ = i_grid[1] - i_grid[0], ni_ = static_cast<int>(i_grid.size());
    b0_ = b_grid[0], db_ = b_grid[1] - b_grid[0], nb_ = static_cast<int>(b_grid.size());
    table_ = get_list<double>(spec, "table");  // (n_l, n_i, 6) row-major
    k_yaw_table_ = get_list<double>(spec, "k_yaw");  // (n_b, 2) row-major
    if (static_cast<int>(table_.size()) != nl_ * ni_ * 6 || static_cast<int>(k_yaw_table_.size()) != nb_ * 2)
      throw std::invalid_argument("gain tables do not match their grids");

    // Leg IK (ik.LegIK.__init__): the legs' joints concatenated left, right.
    lower_ = spec["ik_lower"].cast<VectorXd>();
    upper_ = spec["ik_upper"].cast<VectorXd>();
    posture_ = spec["ik_posture"].cast<VectorXd>();
    ik_pin_q_ = get_list<int>(spec, "ik_pin_q");
    n_ik_ = static_cast<int>(lower_.size());
    ik_iterations_ = spec["ik_iterations"].cast<int>();
    const auto s = spec["ik_settings"].cast<py::dict>();
    sqrt_position_weight_ = std::sqrt(s["position_weight"].cast<double>());
    sqrt_angle_weight_ = std::sqrt(s["angle_weight"].cast<double>());
    damping_ = s["damping"].cast<double>();
    damping_gain_ = s["damping_gain"].cast<double>();
    posture_weight_ = s["posture_weight"].cast<double>();
    converged_step_ = s["converged_step_rad"].cast<double>();
    ik_q_pin_ = q_neutral_;  // LegIK._q_pin: configuration(zeros), the legs' angles set per step
    ae_ = MatrixXd::Zero(10, n_ik_ + 1);
    tm_ = {MatrixXd::Zero(5, 6), MatrixXd::Zero(5, 6)};
    for (auto& tm : tm_) tm.topLeftCorner<3, 3>() = sqrt_position_weight_ * Eigen::Matrix3d::Identity();
    jac_ = MatrixXd::Zero(6, model_.nv);
    for (int i = 0; i < 2; ++i) targets_[i] = {kNaN, kNaN, kNaN, kNaN, kNaN};
    // The persistent box-constrained QP; settings before init, as in LegIK.
    qp_.emplace(n_ik_, 0, 0, true);
    qp_->settings.eps_abs = 1e-10;
    qp_->settings.eps_rel = 0.0;
    qp_->settings.verbose = false;
    qp_->settings.max_iter = 200;
    qp_->settings.initial_guess = proxsuite::proxqp::InitialGuessStatus::WARM_START_WITH_PREVIOUS_RESULT;
    const MatrixXd eye = MatrixXd::Identity(n_ik_, n_ik_);
    const VectorXd zeros = VectorXd::Zero(n_ik_);
    qp_->init(eye, zeros, std::nullopt, std::nullopt, std::nullopt, std::nullopt, std::nullopt, lower_, upper_);
    h_ = MatrixXd::Zero(n_ik_, n_ik_);
    grad_ = VectorXd::Zero(n_ik_);
    q_ = VectorXd::Zero(model_.nq);
    v_ = VectorXd::Zero(model_.nv);
  }

  // The per-leg targets [centre (3), heading, camber] (NaN: free) and the axles they were made from.
  void set_targets(const Eigen::Ref<const Eigen::Matrix<double, 2, 5, Eigen::RowMajor>>& targets,
                   const Eigen::Ref<const Eigen::Matrix<double, 2, 3, Eigen::RowMajor>>& target_axles) {
    for (int i = 0; i < 2; ++i) {
      for (int k = 0; k < 5; ++k) targets_[i][k] = targets(i, k);
      target_axles_[i] = {target_axles(i, 0), target_axles(i, 1), target_axles(i, 2)};
    }
  }

  // The wheels' axles (LegIK.axles, left, right), when the IK was stepped in Python.
  void set_axles(const Eigen::Ref<const Eigen::Matrix<double, 2, 3, Eigen::RowMajor>>& axles) {
    for (int i = 0; i < 2; ++i) axles_[i] = {axles(i, 0), axles(i, 1), axles(i, 2)};
  }

  // BalanceCore.tick from the checked inputs. The estimator's state (x, ψ, previous time and
  // speed; NaN for None), the LQR references and the IK angles come in and go out; the references
  // advance by ref_dt, the robot time since their last update (BalanceCore.tick computes it).
  py::array_t<double> tick(double t_s, const Eigen::Ref<const Eigen::Vector4d>& quat,
                           const Eigen::Ref<const Eigen::Vector3d>& gyro, const Eigen::Ref<const VectorXd>& qj,
                           const Eigen::Ref<const VectorXd>& dqj, double speed, double yaw_rate, double x_ref,
                           double psi_ref, double est_x, double est_psi, double t_prev, double x_dot_prev,
                           const Eigen::Ref<const VectorXd>& ik_q, bool run_ik, double ref_dt) {
    if (qj.size() != nj_ || dqj.size() != nj_ || ik_q.size() != n_ik_)
      throw std::invalid_argument("tick: wrong joint array sizes");
    py::array_t<double> result(2 * nj_ + kIkQ + n_ik_ + kNumScalars);
    double* out = result.mutable_data();
    double* vec = out + 2 * nj_;
    double* sc = vec + kIkQ + n_ik_;

    // ---- StateEstimator.update ----
    if (!std::isnan(t_prev) && t_s <= t_prev)
      throw py::value_error(format("t_s: time %.6f s is not after the previous update (%.6f s)", t_s, t_prev));
    const double n2 = quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3];
    if (!(0.5 < n2 && n2 < 2.0)) throw py::value_error(format("imu_quat_wxyz: not a unit quaternion (norm² %.3g)", n2));
    // estimation.quat_wxyz_to_matrix
    double w = quat[0], x = quat[1], y = quat[2], z = quat[3];
    const double kq = 1.0 / std::sqrt(w * w + x * x + y * y + z * z);
    w *= kq, x *= kq, y *= kq, z *= kq;
    Eigen::Matrix3d r_imu;
    r_imu << 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
             2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
             2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y);
    Eigen::Matrix3d r_base = r_imu;
    Eigen::Vector3d omega = gyro;
    if (!imu_aligned_) {
      r_base = r_imu * base_r_imu_.transpose();
      omega = base_r_imu_ * gyro;
    }
    configuration(qj, q_);
    // RobotModel.velocity
    v_.setZero();
    for (int k = 0; k < nj_; ++k) v_[idx_v_[k]] = dqj[k];
    v_.segment<3>(3) = omega;
    pin::crba(model_, data_, q_, pin::Convention::WORLD);
    const Leg &left = legs_[0], &right = legs_[1];
    const int lf = left.wheel_center_frame_id, rf = right.wheel_center_frame_id;
    const Vec3 cl = to_vec3(pin::updateFramePlacement(model_, data_, lf).translation());
    const Vec3 cr = to_vec3(pin::updateFramePlacement(model_, data_, rf).translation());

    // ---- pendulum._pendulum_and_floats, ground normal = third row of world_R_base ----
    const int wl = left.wheel_joint_id, wr = right.wheel_joint_id;
    const Eigen::Matrix<double, 10, 1> pi_tot = data_.oYcrb[0].toDynamicParameters();
    const Eigen::Matrix<double, 10, 1> pp =
        (pi_tot - data_.oYcrb[wl].toDynamicParameters()) - data_.oYcrb[wr].toDynamicParameters();
    const double m_p = pp[0];
    const Vec3 c_p = {pp[1] / m_p, pp[2] / m_p, pp[3] / m_p};
    const Vec3 y_ax = unit(cl[0] - cr[0], cl[1] - cr[1], cl[2] - cr[2]);
    const Vec3 up = {r_base(2, 0), r_base(2, 1), r_base(2, 2)};
    const double uy = dot(up, y_ax);
    const double zx = up[0] - uy * y_ax[0], zy = up[1] - uy * y_ax[1], zz = up[2] - uy * y_ax[2];
    if (zx * zx + zy * zy + zz * zz < 1e-12) throw py::value_error("ground_normal: zero, or parallel to the wheel axle");
    const Vec3 z_ax = unit(zx, zy, zz);
    const Vec3 x_ax = cross(y_ax, z_ax);
    const Vec3 mid = {0.5 * (cl[0] + cr[0]), 0.5 * (cl[1] + cr[1]), 0.5 * (cl[2] + cr[2])};
    const Vec3 rv = {c_p[0] - mid[0], c_p[1] - mid[1], c_p[2] - mid[2]};
    const double rx = dot(rv, x_ax), rz = dot(rv, z_ax);
    const Vec3 a_l = axle(data_, left), a_r = axle(data_, right);
    const Vec3 p_l = contact(cl, a_l, z_ax, radius_), p_r = contact(cr, a_r, z_ax, radius_);
    const double I_p = axis_inertia(pp, y_ax);
    const double l_p = std::hypot(rx, rz);
    const double tilt = std::atan2(rx, rz);
    const double track = (p_l[0] - p_r[0]) * y_ax[0] + (p_l[1] - p_r[1]) * y_ax[1] + (p_l[2] - p_r[2]) * y_ax[2];
    const double yaw_inertia = axis_inertia(pi_tot, z_ax, &mid);

    // ---- StateEstimator.update, continued: velocities ----
    pin::centerOfMass(model_, data_, q_, v_, true);
    const double m_tot = data_.mass[0], m_l = data_.mass[wl], m_r = data_.mass[wr];
    const double m_pv = m_tot - m_l - m_r;
    const Vec3 vc_l = to_vec3(pin::getFrameVelocity(model_, data_, lf, kLWA).linear());
    const Vec3 vc_r = to_vec3(pin::getFrameVelocity(model_, data_, rf, kLWA).linear());
    const Vec3 v0 = to_vec3(data_.vcom[0]);
    Vec3 vl = vc_l, vr = vc_r;
    if (!wheel_com_at_centre_) {  // subtree CoM velocities of joints > 0 are in their joint's frame
      vl = to_vec3(data_.oMi[wl].rotation() * data_.vcom[wl]);
      vr = to_vec3(data_.oMi[wr].rotation() * data_.vcom[wr]);
    }
    Vec3 rdot;
    for (int i = 0; i < 3; ++i)
      rdot[i] = (m_tot * v0[i] - m_l * vl[i] - m_r * vr[i]) / m_pv - 0.5 * (vc_l[i] + vc_r[i]);
    const double rdx = dot(rdot, x_ax), rdz = dot(rdot, z_ax);
    const double theta_dot = (rdx * rz - rdz * rx) / (rx * rx + rz * rz);
    // Rolling: centre velocity = ω_wheel × (c − p_contact), ω_wheel absolute, in base axes.
    double rolling[2];
    const Vec3* centres[2] = {&cl, &cr};
    const Vec3* contacts[2] = {&p_l, &p_r};
    const int wheels[2] = {wl, wr};
    for (int i = 0; i < 2; ++i) {
      const Vec3 w_abs = to_vec3(pin::getVelocity(model_, data_, wheels[i], kLWA).angular());
      const Vec3& c = *centres[i];
      const Vec3& p = *contacts[i];
      rolling[i] = dot(cross(w_abs, {c[0] - p[0], c[1] - p[1], c[2] - p[2]}), x_ax);
    }
    // StateEstimator._slip_guarded_speed: each wheel's midpoint speed; past the dead band, the
    // one nearer the last estimate.
    const double kin_diff = dot(vc_l, x_ax) - dot(vc_r, x_ax);
    const double s_l = rolling[0] - 0.5 * kin_diff, s_r = rolling[1] + 0.5 * kin_diff;
    double x_dot = 0.5 * (s_l + s_r);
    const double excess = std::abs(s_l - s_r) - slip_deadband_;
    const bool slip = excess > 0.0 && !std::isnan(t_prev);
    if (slip) {
      const double nearer = std::abs(s_l - x_dot_prev) <= std::abs(s_r - x_dot_prev) ? s_l : s_r;
      const double w = std::min(1.0, excess / slip_deadband_);
      x_dot = (1.0 - w) * x_dot + w * nearer;
    }
    // Axle heading in the world and its rate.
    const double lx = cl[0] - cr[0], ly = cl[1] - cr[1], lz = cl[2] - cr[2];
    const double inv = 1.0 / std::sqrt(lx * lx + ly * ly + lz * lz);
    Vec3 ydot;
    for (int i = 0; i < 3; ++i) ydot[i] = (vc_l[i] - vc_r[i]) * inv;
    const double psi_dot = dot(cross(y_ax, ydot), z_ax);
    const double psi_raw = std::atan2(r_base(1, 0) * x_ax[0] + r_base(1, 1) * x_ax[1] + r_base(1, 2) * x_ax[2],
                                      r_base(0, 0) * x_ax[0] + r_base(0, 1) * x_ax[1] + r_base(0, 2) * x_ax[2]);
    const double psi = std::isnan(est_psi) ? psi_raw : est_psi + (py_mod(psi_raw - est_psi + kPi, 2.0 * kPi) - kPi);
    double x_m = est_x;
    if (!std::isnan(t_prev)) x_m += 0.5 * (x_dot + x_dot_prev) * (t_s - t_prev);
    const double roll = std::atan2(r_base(2, 1), r_base(2, 2));
    const double pitch = -std::asin(clamp(r_base(2, 0), -1.0, 1.0));
    const double yaw = std::atan2(r_base(1, 0), r_base(0, 0));
    const double theta = tilt;

    // ---- GainSchedule.lookup(l_p, I_p, wip.yaw_input_gain(ep)) ----
    const double half_track_over_r = track / (2.0 * radius_);
    const double j_yaw = yaw_inertia + spin_inertia_ * (half_track_over_r * half_track_over_r);
    const double b_yaw = track / (2.0 * radius_ * j_yaw);
    const Cell ca = cell(l_p, l0_, dl_, nl_), cc = cell(I_p, i0_, di_, ni_), ce = cell(b_yaw, b0_, db_, nb_);
    const double fa = ca.f, fc = cc.f, fe = ce.f;
    const double wts[4] = {(1 - fa) * (1 - fc), (1 - fa) * fc, fa * (1 - fc), fa * fc};
    const double* corners[4] = {&table_[(ca.k * ni_ + cc.k) * 6], &table_[(ca.k * ni_ + cc.k + 1) * 6],
                                &table_[((ca.k + 1) * ni_ + cc.k) * 6], &table_[((ca.k + 1) * ni_ + cc.k + 1) * 6]};
    double row[6];
    for (int j = 0; j < 6; ++j)
      row[j] = wts[0] * corners[0][j] + wts[1] * corners[1][j] + wts[2] * corners[2][j] + wts[3] * corners[3][j];
    double k_yaw[2];
    for (int j = 0; j < 2; ++j) k_yaw[j] = (1 - fe) * k_yaw_table_[ce.k * 2 + j] + fe * k_yaw_table_[(ce.k + 1) * 2 + j];
    const bool in_range = ca.inside && cc.inside && ce.inside;
    const double theta_eq = row[4], torque_eq = row[5];

    // ---- BalanceCore.tick: references and the LQR law ----
    x_ref += speed * ref_dt;
    if (std::isnan(psi_ref)) psi_ref = psi;
    psi_ref += yaw_rate * ref_dt;
    const double u_fwd = torque_eq - (row[0] * (x_m - x_ref) + row[1] * (x_dot - speed)
                                      + row[2] * (theta - theta_eq) + row[3] * theta_dot);
    const double u_yaw = -(k_yaw[0] * (psi - psi_ref) + k_yaw[1] * (psi_dot - yaw_rate));

    // ---- BalanceCore.tick: IK iterations (LegIK.step) while not converged ----
    VectorXd q_ik = ik_q;
    int steps = 0, failures = 0;
    bool converged = false, refresh = false;
    if (run_ik) {
      for (int it = 0; it < ik_iterations_; ++it) {
        const VectorXd before = q_ik;
        ++steps;
        if (!ik_step(q_ik)) ++failures;
        const double moved = (q_ik - before).squaredNorm();
        if (moved < converged_step_ * converged_step_) {
          converged = true;
          break;
        }
      }
      double change = 0.0;
      for (int i = 0; i < 2; ++i)
        for (int k = 0; k < 3; ++k) change = std::max(change, std::abs(axles_[i][k] - target_axles_[i][k]));
      refresh = change > 1e-6;
    }

    // ---- GravityFeedforward.torques at the measured pose ----
    double* q_des = out;
    double* tau = out + nj_;
    for (int k = 0; k < nj_; ++k) q_des[k] = qj[k], tau[k] = 0.0;
    int col = 0;
    for (const Leg& leg : legs_)
      for (int k : leg.pose_idx) q_des[k] = q_ik[col++];
    gravity_torques(tau, tilt, x_ax, y_ax, z_ax, c_p, m_p, cl, cr, a_l, a_r);

    // ---- BalanceCore.tick: wheel torques, M_right − M_left = u_yaw, M_right + M_left = u_fwd ----
    double m_wl = 0.5 * (u_fwd - u_yaw), m_wr = 0.5 * (u_fwd + u_yaw);
    const double lim_l = effort_[left.wheel_idx], lim_r = effort_[right.wheel_idx];
    m_wl = std::min(std::max(m_wl, -lim_l), lim_l);
    m_wr = std::min(std::max(m_wr, -lim_r), lim_r);
    tau[left.wheel_idx] = left.wheel_forward_sign * m_wl;
    tau[right.wheel_idx] = right.wheel_forward_sign * m_wr;
    for (int k = 0; k < nj_; ++k) tau[k] = std::min(std::max(tau[k], -effort_[k]), effort_[k]);

    // ---- outputs ----
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) vec[kRot + 3 * i + j] = r_base(i, j);
    const Vec3 omega3 = to_vec3(omega);
    auto put = [vec](int at, const Vec3& v) { vec[at] = v[0], vec[at + 1] = v[1], vec[at + 2] = v[2]; };
    put(kOmega, omega3), put(kCom, c_p), put(kMid, mid), put(kAxleAxis, y_ax), put(kForwardAxis, x_ax);
    put(kNormalAxis, z_ax), put(kCentreL, cl), put(kCentreR, cr), put(kAxleL, a_l), put(kAxleR, a_r);
    put(kContactL, p_l), put(kContactR, p_r), put(kIkAxles, axles_[0]), put(kIkAxles + 3, axles_[1]);
    for (int j = 0; j < 4; ++j) vec[kKForward + j] = row[j];
    vec[kKYaw] = k_yaw[0], vec[kKYaw + 1] = k_yaw[1];
    vec[kReference] = x_ref, vec[kReference + 1] = speed, vec[kReference + 2] = theta_eq, vec[kReference + 3] = 0.0;
    for (int k = 0; k < n_ik_; ++k) vec[kIkQ + k] = q_ik[k];
    const double scalars[kNumScalars] = {
        m_wl, m_wr, roll, pitch, yaw, theta, theta_dot, x_m, x_dot, psi, psi_dot, m_p, I_p, l_p, tilt,
        track, yaw_inertia, theta_eq, torque_eq, in_range ? 1.0 : 0.0, x_ref, psi_ref,
        static_cast<double>(steps), static_cast<double>(failures), converged ? 1.0 : 0.0, refresh ? 1.0 : 0.0,
        slip ? 1.0 : 0.0};
    std::copy(scalars, scalars + kNumScalars, sc);
    return result;
  }

  // Offsets of the output's parts, by name: (offset, length).
  py::dict layout() const {
    py::dict d;
    const int v = 2 * nj_;
    auto add = [&d](const char* name, int at, int n) { d[name] = py::make_tuple(at, n); };
    add("q_des", 0, nj_), add("tau", nj_, nj_), add("base_rotation", v + kRot, 9), add("omega", v + kOmega, 3);
    add("com", v + kCom, 3), add("axle_midpoint", v + kMid, 3), add("axle_axis", v + kAxleAxis, 3);
    add("forward_axis", v + kForwardAxis, 3), add("normal_axis", v + kNormalAxis, 3);
    add("centre_left", v + kCentreL, 3), add("centre_right", v + kCentreR, 3);
    add("axle_left", v + kAxleL, 3), add("axle_right", v + kAxleR, 3);
    add("contact_left", v + kContactL, 3), add("contact_right", v + kContactR, 3);
    add("k_forward", v + kKForward, 4), add("k_yaw", v + kKYaw, 2), add("reference", v + kReference, 4);
    add("ik_axles", v + kIkAxles, 6), add("ik_q", v + kIkQ, n_ik_);
    const int s = v + kIkQ + n_ik_;
    add("scalars", s, kNumScalars);
    py::list names;
    for (const char* name : kScalarNames) names.append(name);
    d["scalar_names"] = names;
    return d;
  }

  // Model facts for the equality test.
  py::dict model_info() const {
    py::dict d;
    d["njoints"] = model_.njoints, d["nq"] = model_.nq, d["nv"] = model_.nv;
    std::vector<std::string> names;
    for (const auto& f : model_.frames) names.push_back(f.name);
    d["frame_names"] = names;
    return d;
  }

 private:
  // RobotModel.configuration: base at the origin (identity), continuous joints as (cos, sin).
  void configuration(const Eigen::Ref<const VectorXd>& qj, VectorXd& q) const {
    q = q_neutral_;
    for (size_t i = 0; i < rev_k_.size(); ++i) q[rev_q_[i]] = qj[rev_k_[i]];
    for (size_t i = 0; i < cont_k_.size(); ++i) {
      q[cont_q_[i]] = std::cos(qj[cont_k_[i]]);
      q[cont_q_[i] + 1] = std::sin(qj[cont_k_[i]]);
    }
  }

  // RobotModel.axle: the wheel's unit axle (pointing left) from its parent joint's rotation.
  Vec3 axle(const pin::Data& data, const Leg& leg) const {
    const Eigen::Matrix3d& r = data.oMi[leg.wheel_parent_joint_id].rotation();
    const Eigen::Vector3d& a = leg.axle_in_parent;
    return {r(0, 0) * a[0] + r(0, 1) * a[1] + r(0, 2) * a[2], r(1, 0) * a[0] + r(1, 1) * a[1] + r(1, 2) * a[2],
            r(2, 0) * a[0] + r(2, 1) * a[1] + r(2, 2) * a[2]};
  }

  // LegIK._linearize: weighted task rows and errors [a | e] at the leg angles q_legs.
  void linearize(const VectorXd& q_legs) {
    for (int k = 0; k < n_ik_; ++k) ik_q_pin_[ik_pin_q_[k]] = q_legs[k];
    pin::computeJointJacobians(model_, data_ik_, ik_q_pin_);
    const double sw = sqrt_angle_weight_;
    int offset = 0;
    for (int i = 0; i < 2; ++i) {
      const Leg& leg = legs_[i];
      const std::array<double, 5>& t = targets_[i];
      MatrixXd& tm = tm_[i];
      const int fid = leg.wheel_center_frame_id;
      const Eigen::Vector3d position = pin::updateFramePlacement(model_, data_ik_, fid).translation();
      jac_.setZero();
      pin::getFrameJacobian(model_, data_ik_, fid, kLWA, jac_);
      const int r = 5 * i;
      for (int k = 0; k < 3; ++k) ae_(r + k, n_ik_) = t[k] - position[k];
      double e_head = 0.0, e_camb = 0.0;
      const bool free_heading = std::isnan(t[3]), free_camber = std::isnan(t[4]);
      if (free_heading && free_camber) {
        tm.bottomRightCorner<2, 3>().setZero();
      } else {
        const Vec3 a = axle(data_ik_, leg);
        axles_[i] = a;
        const double ax = a[0], ay = a[1], az = a[2];
        if (free_heading) {
          tm.block<1, 3>(3, 3).setZero();
        } else {
          e_head = wrap(t[3] - std::atan2(-ax, ay));
          const double k = -az / (ax * ax + ay * ay);
          tm(3, 3) = sw * k * ax, tm(3, 4) = sw * k * ay, tm(3, 5) = sw;
        }
        if (free_camber) {
          tm.block<1, 3>(4, 3).setZero();
        } else {
          e_camb = t[4] - std::asin(clamp(az, -1.0, 1.0));
          const double k = sw / std::sqrt(std::max(1e-12, 1.0 - az * az));
          tm(4, 3) = k * ay, tm(4, 4) = -k * ax, tm(4, 5) = 0.0;
        }
      }
      ae_(r + 3, n_ik_) = sw * e_head;
      ae_(r + 4, n_ik_) = sw * e_camb;
      // ae[r:r+5, leg columns] = tm @ jac[:, leg velocity indices]
      const int size = static_cast<int>(leg.pose_idx_v.size());
      for (int row = 0; row < 5; ++row)
        for (int c = 0; c < size; ++c) {
          double acc = 0.0;
          for (int k = 0; k < 6; ++k) acc += tm(row, k) * jac_(k, leg.pose_idx_v[c]);
          ae_(r + row, offset + c) = acc;
        }
      offset += size;
    }
  }

  // LegIK.step from q (updated in place when the QP is solved); returns whether it was solved.
  bool ik_step(VectorXd& q) {
    linearize(q);
    const int n = n_ik_;
    const MatrixXd m = ae_.transpose() * ae_;
    const double diag = damping_ + damping_gain_ * m(n, n) + posture_weight_;
    h_ = m.topLeftCorner(n, n);
    for (int k = 0; k < n; ++k) h_(k, k) += diag;
    // ½ (x − q)ᵀ H (x − q) − (aᵀe − w_post (q − q_post))ᵀ (x − q)  ->  linear term in x
    grad_ = posture_weight_ * (q - posture_) - m.col(n).head(n) - h_ * q;
    qp_->update(h_, grad_, std::nullopt, std::nullopt, std::nullopt, std::nullopt, std::nullopt,
                std::nullopt, std::nullopt, false);
    qp_->solve();
    if (qp_->results.info.status != proxsuite::proxqp::QPSolverOutput::PROXQP_SOLVED) return false;
    q = qp_->results.x.cwiseMax(lower_).cwiseMin(upper_);  // solver round-off
    return true;
  }

  // GravityFeedforward.torques: leg torques of the balanced attitude with the contact forces along
  // the pendulum's up axis, split by the roll-moment balance; added into tau (zeros on entry).
  void gravity_torques(double* tau, double tilt, const Vec3& x_ax, const Vec3& y_ax, const Vec3& z_ax,
                       const Vec3& com, double m_p, const Vec3& cl, const Vec3& cr, const Vec3& a_l,
                       const Vec3& a_r) {
    const double st = std::sin(tilt), ct = std::cos(tilt);
    const Vec3 u = {st * x_ax[0] + ct * z_ax[0], st * x_ax[1] + ct * z_ax[1], st * x_ax[2] + ct * z_ax[2]};
    model_ff_.gravity.linear() = Eigen::Vector3d(-g_ * u[0], -g_ * u[1], -g_ * u[2]);
    const Vec3 p_l = contact(cl, a_l, u, radius_), p_r = contact(cr, a_r, u, radius_);
    const double m_w = 0.5 * wheel_mass_;
    const double com_y = (m_p * dot(com, y_ax) + m_w * (dot(cl, y_ax) + dot(cr, y_ax))) / (m_p + wheel_mass_);
    const double y_l = dot(p_l, y_ax), y_r = dot(p_r, y_ax);
    const double f_l = weight_ * (com_y - y_r) / (y_l - y_r);
    const double f_r = weight_ - f_l;
    pin::forwardKinematics(model_ff_, data_ff_, q_);
    const Vec3* points[2] = {&p_l, &p_r};
    const double forces[2] = {f_l, f_r};
    for (int i = 0; i < 2; ++i) {
      // Force on the wheel at p, as a wrench about the base origin, moved into the joint frame.
      const Vec3& p = *points[i];
      const double fz = forces[i];
      const pin::Force wrench(Eigen::Vector3d(fz * u[0], fz * u[1], fz * u[2]),
                              Eigen::Vector3d(fz * (p[1] * u[2] - p[2] * u[1]), fz * (p[2] * u[0] - p[0] * u[2]),
                                              fz * (p[0] * u[1] - p[1] * u[0])));
      const int jid = legs_[i].wheel_joint_id;
      fext_[jid] = data_ff_.oMi[jid].actInv(wrench);
    }
    const VectorXd& tau_all = pin::computeStaticTorque(model_ff_, data_ff_, q_, fext_);
    for (const Leg& leg : legs_)
      for (size_t k = 0; k < leg.pose_idx.size(); ++k) tau[leg.pose_idx[k]] = tau_all[leg.pose_idx_v[k]];
  }

  pin::Model model_, model_ff_;
  pin::Data data_, data_ff_, data_ik_;
  std::vector<pin::Force> fext_;
  int nj_ = 0;
  std::vector<int> rev_k_, rev_q_, cont_k_, cont_q_, idx_v_;
  VectorXd q_neutral_, effort_, q_, v_;
  std::vector<Leg> legs_;
  bool imu_aligned_ = true, wheel_com_at_centre_ = true;
  double slip_deadband_ = 0.2;  // estimation.SLIP_DEADBAND_M_S
  Eigen::Matrix3d base_r_imu_;
  double radius_ = 0.0, wheel_mass_ = 0.0, spin_inertia_ = 0.0, g_ = 0.0, weight_ = 0.0, dt_ = 0.0;
  double l0_ = 0.0, dl_ = 0.0, i0_ = 0.0, di_ = 0.0, b0_ = 0.0, db_ = 0.0;
  int nl_ = 0, ni_ = 0, nb_ = 0;
  std::vector<double> table_, k_yaw_table_;
  VectorXd lower_, upper_, posture_, ik_q_pin_, grad_;
  MatrixXd ae_, jac_, h_;
  std::array<MatrixXd, 2> tm_;
  std::vector<int> ik_pin_q_;
  int n_ik_ = 0, ik_iterations_ = 1;
  double sqrt_position_weight_ = 1.0, sqrt_angle_weight_ = 1.0, damping_ = 0.0, damping_gain_ = 0.0;
  double posture_weight_ = 0.0, converged_step_ = 0.0;
  std::array<Vec3, 2> axles_{}, target_axles_{};
  std::array<std::array<double, 5>, 2> targets_{};
  std::optional<proxsuite::proxqp::dense::QP<double>> qp_;
};

}  // namespace

PYBIND11_MODULE(_whleaper_native, m) {
  m.doc() = "Native BalanceCore.tick (see whleaper/control/native/tick.cpp)";
  py::class_<NativeCore>(m, "NativeCore")
      .def(py::init<const py::dict&>(), py::arg("spec"))
      .def("set_targets", &NativeCore::set_targets, py::arg("targets"), py::arg("target_axles"))
      .def("set_axles", &NativeCore::set_axles, py::arg("axles"))
      .def("tick", &NativeCore::tick, py::arg("t_s"), py::arg("quat"), py::arg("gyro"), py::arg("qj"),
           py::arg("dqj"), py::arg("speed"), py::arg("yaw_rate"), py::arg("x_ref"), py::arg("psi_ref"),
           py::arg("est_x"), py::arg("est_psi"), py::arg("t_prev"), py::arg("x_dot_prev"), py::arg("ik_q"),
           py::arg("run_ik"), py::arg("ref_dt"))
      .def("layout", &NativeCore::layout)
      .def("model_info", &NativeCore::model_info);
  mit::bind(m);  // the motor frames' codec (mit_codec.hpp)
  mip::bind(m);  // the IMU's MIP stream (mip_stream.hpp)
  bridge::bind(m);  // the bridge's state message (bridge_state.hpp)
  wire::bind(m);  // the robot side's command intake (command_decoder.hpp)
}
