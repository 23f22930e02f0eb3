<?xml version="1.0"?>
<!--
  companion MAVLink dialect: the accelerometer-array input and the drift-estimate output.

  MAVLink 2 only (message ids above 255).  The field names, types, order and units below are a
  contract with the accelerometer board's firmware: they determine CRC_EXTRA, so any change breaks
  the link.  mavgen reorders fields on the wire by type size; the order here is the XML order.

  Regenerate the Python module after editing: python tools/gen_dialect.py
-->
<mavlink>
  <include>common.xml</include>
  <enums>
    <enum name="COMPANION_METHOD">
      <description>Drift estimation method running on the companion.</description>
      <entry value="0" name="COMPANION_METHOD_EKF">
        <description>Extended Kalman filter over the gyro and accelerometer-array measurements.</description>
      </entry>
      <entry value="1" name="COMPANION_METHOD_PAPER">
        <description>Reference method with constant measurement noise.</description>
      </entry>
      <entry value="2" name="COMPANION_METHOD_OFF">
        <description>No compensation: the raw gyro is passed through.</description>
      </entry>
    </enum>
    <enum name="COMPANION_HEALTH">
      <description>Health of the companion's drift estimate.</description>
      <entry value="0" name="COMPANION_HEALTH_OK">
        <description>Estimate valid and inputs fresh.</description>
      </entry>
      <entry value="1" name="COMPANION_HEALTH_ALIGNING">
        <description>Initial alignment at rest in progress; the estimate is not yet valid.</description>
      </entry>
      <entry value="2" name="COMPANION_HEALTH_DEGRADED">
        <description>An input stream is stale or innovations are being rejected.</description>
      </entry>
      <entry value="3" name="COMPANION_HEALTH_FAILED">
        <description>No usable estimate; the output falls back to the raw gyro.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="53100" name="ACCEL_ARRAY">
      <description>A batch of samples from an array of single-axis accelerometers. Sample s of channel c is accel[s*channels + c] (sample-major); sample s was taken at time_usec + s*sample_interval_us. Entries beyond channels*count are unused and should be 0.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the first sample in the batch (time since system boot or UNIX epoch; the sender's sensor clock).</field>
      <field type="uint16_t" name="sample_interval_us" units="us">Spacing of consecutive samples.</field>
      <field type="uint8_t" name="channels">Number of channels per sample (1..12).</field>
      <field type="uint8_t" name="count">Number of samples in this message (channels*count &lt;= 60).</field>
      <field type="float[60]" name="accel" units="m/s/s">Specific force along each channel's sensing axis, sample-major: accel[s*channels + c].</field>
    </message>
    <message id="53101" name="GYRO_DRIFT_ESTIMATE">
      <description>The companion's current estimate of the gyro drift, for the flight controller or a ground station.</description>
      <field type="uint64_t" name="time_usec" units="us">Sensor time of the newest sample included in the estimate.</field>
      <field type="float[3]" name="gyro_bias" units="rad/s">Total estimated gyro drift (constant plus random-walk part), body frame FRD.</field>
      <field type="float[3]" name="gyro_bias_std" units="rad/s">1-sigma uncertainty of gyro_bias, body frame FRD.</field>
      <field type="float[3]" name="accel_bias" units="m/s/s">Estimated accelerometer drift terms.</field>
      <field type="float" name="nis">Normalised innovation squared of the last update (NaN if none yet).</field>
      <field type="uint8_t" name="method" enum="COMPANION_METHOD">Estimation method.</field>
      <field type="uint8_t" name="health" enum="COMPANION_HEALTH">Health of the estimate.</field>
    </message>
  </messages>
</mavlink>
